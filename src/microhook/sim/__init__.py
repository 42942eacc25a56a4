"""Simulator of the paper's rig: frames and camera (``geometry``), setups as data
(``config``), optics (``optics``), scene sampling (``scene``), rasterisation and
compositing (``render``), needle-loop contact (``contact``) and the Gymnasium env
(``env``)."""
