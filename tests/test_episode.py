"""Episode format: round trip, atomic writes, and a reader that rejects every corruption."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from microhook.data import episode as episode_module
from microhook.data.episode import (
    FORMAT_VERSION,
    Episode,
    EpisodeError,
    FrameReader,
    GroundTruth,
    episode_paths,
    read_episode,
    read_episode_meta,
    write_episode,
)
from microhook.sim.geometry import rotation_camera_from_robot

FUZZ = settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
T_THR = 3


def make_episode(t: int = 6, h: int = 32, w: int = 32, gt: bool = True, seed: int = 0) -> Episode:
    """A small valid episode: threading from cycle min(T_THR, t - 1) on."""
    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.integers(-20, 21, (t, 3)), axis=0).astype(np.float64)
    thr = (np.arange(t) >= min(T_THR, t - 1)).astype(np.uint8)
    truth = None
    if gt:
        lo = rng.uniform(-5, 30, (t, 2))
        box = np.concatenate([lo, lo + rng.uniform(0, 10, (t, 2))], axis=1).astype(np.float32)
        truth = GroundTruth(
            tip_box=box,
            loop_box=box[::-1].copy(),
            tip_R=pos + 0.5,
            loop_R=np.tile([10.0, -20.0, 900.0], (t, 1)),
            tip_defocus_um=rng.normal(0, 100, t).astype(np.float32),
            loop_defocus_um=np.zeros(t, np.float32),
            contact=thr.copy(),
            loop_pose=json.dumps({"center_R": [10.0, -20.0, 900.0], "normal_R": [0, 0, 1]}),
        )
    return Episode(
        images=rng.integers(0, 256, (t, h, w, 3), dtype=np.uint8),
        position_R=pos,
        threading=thr,
        command=rng.normal(0, 10, (t, 3)),
        command_frame=thr.copy(),
        R_CR=rotation_camera_from_robot(np.pi / 6),
        um_per_px=2.3,
        control_period_s=0.15,
        setup="standard",
        seed=seed,
        needle="demo",
        source="sim-expert",
        success=True,
        outcome="success",
        setup_config=json.dumps({"name": "standard", "optics": {"tilt_deg": 30.0}}),
        needle_config=json.dumps({"tip_length_um": 300.0}),
        gt=truth,
    )


def assert_same(a: Episode, b: Episode, images: bool = True) -> None:
    """Field-by-field equality, dtypes included."""
    for f in dataclasses.fields(Episode):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "images" and not images:
            assert y is None
        elif f.name == "gt":
            assert (x is None) == (y is None)
            if x is not None:
                for g in dataclasses.fields(GroundTruth):
                    u, v = getattr(x, g.name), getattr(y, g.name)
                    if isinstance(u, np.ndarray):
                        assert u.dtype == v.dtype
                    np.testing.assert_array_equal(u, v, err_msg=g.name)
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype, f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert type(x) is type(y) and x == y, f.name


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def original() -> Episode:
    return make_episode()


@pytest.fixture(scope="module")
def template(tmp_path_factory: pytest.TempPathFactory, original: Episode) -> bytes:
    path = tmp_path_factory.mktemp("template") / "episode.h5"
    write_episode(path, original)
    return path.read_bytes()


@pytest.fixture
def scratch() -> Iterator[Path]:
    """A fresh directory per hypothesis example (tmp_path is shared by all examples)."""
    with tempfile.TemporaryDirectory() as d:
        yield Path(d)


def read_rejects(path: Path, field: str | None = None) -> EpisodeError:
    """read_episode raises EpisodeError (naming ``field``) and leaves the bytes unchanged."""
    before = sha256(path)
    with pytest.raises(EpisodeError) as info:
        read_episode(path)
    assert sha256(path) == before
    assert str(path) in str(info.value)
    if field is not None:
        assert info.value.field == field, str(info.value)
        assert f"'{field}'" in str(info.value)
    return info.value


# ----------------------------------------------------------------------------- round trip


@pytest.mark.parametrize(
    ("t", "h", "w", "gt", "compression"),
    [(6, 32, 32, True, "gzip"), (1, 17, 23, False, "lzf"), (9, 8, 40, True, "lzf")],
)
def test_round_trip(tmp_path: Path, t: int, h: int, w: int, gt: bool, compression: str) -> None:
    ep = make_episode(t, h, w, gt)
    path = tmp_path / "ep.h5"
    write_episode(path, ep, compression=compression)  # type: ignore[arg-type]
    assert_same(ep, read_episode(path))
    assert_same(ep, read_episode(path, images=False), images=False)
    assert read_episode(path).format_version == FORMAT_VERSION
    meta = read_episode_meta(path)
    assert (meta.n_frames, meta.image_shape, meta.has_ground_truth) == (t, (h, w), gt)
    assert (meta.setup, meta.seed, meta.source, meta.success) == ("standard", 0, "sim-expert", True)


def test_optional_fields_and_unicode(tmp_path: Path) -> None:
    ep = dataclasses.replace(
        make_episode(gt=False), setup_config=None, needle_config=None, outcome="", setup="rig µ"
    )
    write_episode(tmp_path / "ep.h5", ep)
    back = read_episode(tmp_path / "ep.h5")
    assert_same(ep, back)
    assert back.setup_config is None and back.outcome == ""


def test_numpy_scalars_are_accepted_and_read_back_as_python(tmp_path: Path) -> None:
    ep = dataclasses.replace(
        make_episode(), seed=np.int64(7), success=np.bool_(False), um_per_px=np.float32(2.5)
    )
    write_episode(tmp_path / "ep.h5", ep)
    back = read_episode(tmp_path / "ep.h5")
    assert (back.seed, back.success, back.um_per_px) == (7, False, 2.5)
    assert (type(back.seed), type(back.success), type(back.um_per_px)) == (int, bool, float)
    with pytest.raises(EpisodeError, match="seed"):
        write_episode(tmp_path / "ep.h5", dataclasses.replace(ep, seed=True))


def test_images_are_chunked_per_frame_and_compressed(tmp_path: Path) -> None:
    write_episode(tmp_path / "ep.h5", make_episode())
    with h5py.File(tmp_path / "ep.h5", "r") as f:
        assert f["images"].chunks == (1, 32, 32, 3)
        assert f["images"].compression == "gzip"
        assert all(f[k].fletcher32 for k in ("images", "position_R", "gt/tip_box"))


def test_frame_reader(tmp_path: Path, original: Episode) -> None:
    write_episode(tmp_path / "ep.h5", original)
    with FrameReader(tmp_path / "ep.h5") as frames:
        assert len(frames) == 6 and frames.image_shape == (32, 32)
        for t in range(6):
            np.testing.assert_array_equal(frames[t], original.images[t])
        with pytest.raises(IndexError):
            frames[6]


def test_episode_paths_skip_temporary_files(tmp_path: Path) -> None:
    for name in ("b.h5", "a.h5", ".a.h5.123.ab.tmp", "notes.txt"):
        (tmp_path / name).write_bytes(b"")
    assert [p.name for p in episode_paths(tmp_path)] == ["a.h5", "b.h5"]


# ----------------------------------------------------------------------------- writing


def test_write_rejects_an_invalid_episode_and_keeps_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "ep.h5"
    write_episode(path, make_episode())
    before = sha256(path)
    bad = make_episode()
    bad.position_R[2, 1] = np.nan
    with pytest.raises(EpisodeError, match="position_R"):
        write_episode(path, bad)
    with pytest.raises(EpisodeError, match="images"):
        write_episode(path, dataclasses.replace(make_episode(), images=None))
    with pytest.raises(EpisodeError, match="position_R"):
        write_episode(path, dataclasses.replace(bad, position_R=bad.position_R.astype(np.float32)))
    assert sha256(path) == before
    assert sorted(os.listdir(tmp_path)) == ["ep.h5"]


def test_write_failure_midway_leaves_no_partial_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "ep.h5"
    write_episode(path, make_episode(seed=1))
    before = sha256(path)

    def crash(f: h5py.File, ep: Episode, compression: str) -> None:
        f.create_dataset("images", data=ep.images)
        raise OSError("disk full")

    monkeypatch.setattr(episode_module, "_write", crash)
    with pytest.raises(OSError, match="disk full"):
        write_episode(path, make_episode(seed=2))
    with pytest.raises(OSError, match="disk full"):
        write_episode(tmp_path / "new.h5", make_episode())
    assert sha256(path) == before
    assert sorted(os.listdir(tmp_path)) == ["ep.h5"]


# ----------------------------------------------------------------------------- reading errors


def test_error_message_names_file_field_and_expectation(tmp_path: Path, template: bytes) -> None:
    path = tmp_path / "ep.h5"
    path.write_bytes(template)
    with h5py.File(path, "r+") as f:
        data = f["threading"][()]
        del f["threading"]
        f.create_dataset("threading", data=data.astype(np.int32))
    err = read_rejects(path, "threading")
    assert "expected uint8 array of shape (T,) with T = 6" in str(err)
    assert "got int32" in str(err)


@pytest.mark.parametrize(
    "content",
    [b"", b"not an hdf5 file\n", bytes(range(256)) * 40, b"\x89HDF\r\n\x1a\n" + b"\0" * 100],
)
def test_not_hdf5(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "ep.h5"
    path.write_bytes(content)
    read_rejects(path, "<file>")
    with pytest.raises(EpisodeError):
        read_episode_meta(path)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(EpisodeError, match="<file>"):
        read_episode(tmp_path / "absent.h5")


def test_reading_never_modifies_the_file(tmp_path: Path, template: bytes) -> None:
    path = tmp_path / "ep.h5"
    path.write_bytes(template)
    os.chmod(path, 0o444)  # a writable open would fail
    read_episode(path)
    read_episode_meta(path)
    FrameReader(path).close()
    assert path.read_bytes() == template


@FUZZ
@given(cut=st.integers(0, 10**9))
def test_truncated_files_are_rejected(scratch: Path, template: bytes, cut: int) -> None:
    path = scratch / "ep.h5"
    path.write_bytes(template[: cut % len(template)])
    read_rejects(path)


@FUZZ
@given(
    flips=st.lists(st.tuples(st.integers(0, 10**9), st.integers(1, 255)), min_size=1, max_size=8)
)
def test_flipped_bytes_are_rejected_or_harmless(
    scratch: Path, template: bytes, original: Episode, flips: list[tuple[int, int]]
) -> None:
    """Metadata and data are checksummed: a flip raises, unless it hit bytes HDF5 never
    reads (free space, padding), in which case the episode read back is unchanged."""
    data = bytearray(template)
    for offset, mask in flips:
        data[offset % len(data)] ^= mask
    path = scratch / "ep.h5"
    path.write_bytes(bytes(data))
    before = sha256(path)
    try:
        back = read_episode(path)
    except EpisodeError:
        pass
    else:
        assert_same(original, back)
    assert sha256(path) == before


def corrupt(path: Path, edit: Callable[[h5py.File], None]) -> None:
    with h5py.File(path, "r+") as f:
        edit(f)


def replace_dataset(f: h5py.File, name: str, data: np.ndarray) -> None:
    del f[name]
    f.create_dataset(name, data=data)


DATASETS = [
    "images",
    "position_R",
    "threading",
    "command",
    "command_frame",
    *(f"gt/{n}" for n in episode_module._GT_ARRAYS),
]
REQUIRED_ATTRS = [
    "format_version",
    "R_CR",
    "um_per_px",
    "control_period_s",
    "setup",
    "seed",
    "needle",
    "source",
    "success",
    "outcome",
]


@FUZZ
@given(key=st.sampled_from([*DATASETS, *REQUIRED_ATTRS, "gt/loop_pose"]))
def test_missing_key(scratch: Path, template: bytes, key: str) -> None:
    path = scratch / "ep.h5"
    path.write_bytes(template)
    group, _, name = key.rpartition("/")

    def edit(f: h5py.File) -> None:
        g = f[group] if group else f
        if name in g:
            del g[name]
        else:
            del g.attrs[name]

    corrupt(path, edit)
    read_rejects(path, key)


OTHER_DTYPES = [np.float16, np.float32, np.float64, np.int8, np.int16, np.int64, np.uint16]


@FUZZ
@given(key=st.sampled_from(DATASETS), dtype=st.sampled_from(OTHER_DTYPES))
def test_wrong_dtype(scratch: Path, template: bytes, key: str, dtype: type) -> None:
    path = scratch / "ep.h5"
    path.write_bytes(template)
    with h5py.File(path, "r") as f:
        data = f[key][()]
    if data.dtype == np.dtype(dtype):
        dtype = np.int32
    corrupt(path, lambda f: replace_dataset(f, key, data.astype(dtype)))
    read_rejects(path, key)


@FUZZ
@given(key=st.sampled_from(DATASETS), change=st.sampled_from(["rows", "cols", "ndim", "scalar"]))
def test_wrong_shape(scratch: Path, template: bytes, key: str, change: str) -> None:
    path = scratch / "ep.h5"
    path.write_bytes(template)
    with h5py.File(path, "r") as f:
        data = f[key][()]
    if change == "rows":
        data = data[:-1]
    elif change == "cols":
        data = np.concatenate([data, data[..., :1]], axis=-1) if data.ndim > 1 else data[:, None]
    elif change == "ndim":
        data = data[None]
    else:
        data = data.flat[0]
    corrupt(path, lambda f: replace_dataset(f, key, data))
    # A changed T is reported either at the field or, for position_R (which fixes T), later.
    err = read_rejects(path)
    assert err.field == key or (key == "position_R" and change == "rows"), str(err)


FLOAT_DATASETS = ["position_R", "command", "gt/tip_box", "gt/loop_box", "gt/tip_R", "gt/loop_R"]
FLOAT_DATASETS += ["gt/tip_defocus_um", "gt/loop_defocus_um"]


@FUZZ
@given(
    key=st.sampled_from(FLOAT_DATASETS),
    value=st.sampled_from([np.nan, np.inf, -np.inf]),
    where=st.integers(0, 10**6),
)
def test_non_finite_values(
    scratch: Path, template: bytes, key: str, value: float, where: int
) -> None:
    path = scratch / "ep.h5"
    path.write_bytes(template)

    def edit(f: h5py.File) -> None:
        data = f[key][()]
        data.flat[where % data.size] = value
        f[key][...] = data

    corrupt(path, edit)
    read_rejects(path, key)


@FUZZ
@given(
    key=st.sampled_from(["R_CR", "um_per_px", "control_period_s"]),
    value=st.sampled_from([np.nan, np.inf, -np.inf]),
)
def test_non_finite_attributes(scratch: Path, template: bytes, key: str, value: float) -> None:
    path = scratch / "ep.h5"
    path.write_bytes(template)

    def edit(f: h5py.File) -> None:
        attr = np.array(f.attrs[key])
        attr.flat[0] = value
        f.attrs[key] = attr

    corrupt(path, edit)
    read_rejects(path, key)


@pytest.mark.parametrize(
    ("key", "text"),
    [
        ("setup_config", '{"a": NaN}'),
        ("setup_config", "[1, 2]"),
        ("needle_config", "{broken"),
        ("gt/loop_pose", '{"c": Infinity}'),
    ],
)
def test_bad_json(tmp_path: Path, template: bytes, key: str, text: str) -> None:
    path = tmp_path / "ep.h5"
    path.write_bytes(template)
    group, _, name = key.rpartition("/")
    corrupt(path, lambda f: (f[group] if group else f).attrs.__setitem__(name, text))
    read_rejects(path, key)


@FUZZ
@given(t=st.integers(T_THR + 1, 5))
def test_threading_flag_going_back_to_zero(scratch: Path, template: bytes, t: int) -> None:
    path = scratch / "ep.h5"
    path.write_bytes(template)

    def edit(f: h5py.File) -> None:
        flag = f["threading"][()]
        flag[t] = 0
        f["threading"][...] = flag

    corrupt(path, edit)
    err = read_rejects(path, "threading")
    assert f"1 -> 0 at cycle {t}" in str(err)


@FUZZ
@given(key=st.sampled_from(["threading", "command_frame", "gt/contact"]), value=st.integers(2, 255))
def test_flags_must_be_binary(scratch: Path, template: bytes, key: str, value: int) -> None:
    path = scratch / "ep.h5"
    path.write_bytes(template)

    def edit(f: h5py.File) -> None:
        data = f[key][()]
        data[-1] = value
        f[key][...] = data

    corrupt(path, edit)
    read_rejects(path, key)


@FUZZ
@given(
    version=st.one_of(
        st.integers(-(2**62), 2**62).filter(lambda v: v != FORMAT_VERSION),
        st.sampled_from([1.0, "1", True]),
    )
)
def test_unknown_format_version(scratch: Path, template: bytes, version: object) -> None:
    path = scratch / "ep.h5"
    path.write_bytes(template)
    corrupt(path, lambda f: f.attrs.__setitem__("format_version", version))
    read_rejects(path, "format_version")
    with pytest.raises(EpisodeError, match="format_version"):
        read_episode_meta(path)


@FUZZ
@given(
    kind=st.sampled_from(["scale", "shear", "reflect", "zero"]),
    amount=st.floats(1e-4, 10.0),
)
def test_r_cr_not_orthonormal(scratch: Path, template: bytes, kind: str, amount: float) -> None:
    path = scratch / "ep.h5"
    path.write_bytes(template)
    r = rotation_camera_from_robot(np.pi / 6)
    bad = {
        "scale": r * (1.0 + amount),
        "shear": r + np.array([[0, amount, 0], [0, 0, 0], [0, 0, 0]]),
        "reflect": r * np.array([[-1.0], [1.0], [1.0]]),
        "zero": np.zeros((3, 3)),
    }[kind]
    corrupt(path, lambda f: f.attrs.__setitem__("R_CR", bad))
    read_rejects(path, "R_CR")


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("source", "simulation"),
        ("success", 1),
        ("seed", 1.5),
        ("um_per_px", -2.3),
        ("control_period_s", 0.0),
        ("setup", 3),
        ("R_CR", np.eye(4)),
        ("R_CR", np.eye(3, dtype=np.float32)),
    ],
)
def test_bad_attribute_values(tmp_path: Path, template: bytes, key: str, value: object) -> None:
    path = tmp_path / "ep.h5"
    path.write_bytes(template)
    corrupt(path, lambda f: f.attrs.__setitem__(key, value))
    read_rejects(path, key)


def test_inverted_box(tmp_path: Path, template: bytes) -> None:
    path = tmp_path / "ep.h5"
    path.write_bytes(template)

    def edit(f: h5py.File) -> None:
        box = f["gt/tip_box"][()]
        box[2] = box[2, [2, 1, 0, 3]] + np.float32([1, 0, 0, 0])
        f["gt/tip_box"][...] = box

    corrupt(path, edit)
    read_rejects(path, "gt/tip_box")


def test_gt_must_be_a_group(tmp_path: Path, template: bytes) -> None:
    path = tmp_path / "ep.h5"
    path.write_bytes(template)

    def edit(f: h5py.File) -> None:
        del f["gt"]
        f.create_dataset("gt", data=np.zeros(3))

    corrupt(path, edit)
    read_rejects(path, "gt")


@pytest.mark.parametrize("key", DATASETS)
def test_a_flipped_data_byte_fails_the_checksum(tmp_path: Path, template: bytes, key: str) -> None:
    path = tmp_path / "ep.h5"
    path.write_bytes(template)
    with h5py.File(path, "r") as f:
        chunk = f[key].id.get_chunk_info(0)
    data = bytearray(template)
    data[chunk.byte_offset + chunk.size // 2] ^= 0x10
    path.write_bytes(bytes(data))
    read_rejects(path, key)
