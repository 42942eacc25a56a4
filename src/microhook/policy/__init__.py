"""Policies: frozen vision backbones, object attention, ACGL, modulation, ACT and baselines."""
