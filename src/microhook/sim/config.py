"""Setup files: every parameter that differs between evaluation setups, as dataclasses.

A setup file is YAML. It may start with ``inherits: NAME`` (a built-in setup or a path)
and then override any field; unknown fields, wrong types and out-of-range values are
rejected with an error that names the file and the dotted field. All lengths are in
micrometres (um), angles in degrees, colours are linear RGB factors in [0, 1].
See ``docs/setups.md`` for the meaning of each field.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

SETUP_DIR = Path(__file__).parent / "setups"
BUILTIN_SETUPS = ("standard", "hard_position", "new_background", "new_angle", "new_fme")

CALIBRATED_CONTACT_TOLERANCE = 1.75
"""The default ``fme.contact_tolerance``: the strictest swept member of the thresholds
family that meets the paper's evidence about its operator (``microhook bench
contact-calibration``, docs/simulator.md, "Calibration")."""

CONTACTS: dict[str, dict[str, Any]] = {
    "calibrated": {
        "contact_model": "thresholds",
        "contact_tolerance": CALIBRATED_CONTACT_TOLERANCE,
    },
    "strict": {"contact_model": "thresholds", "contact_tolerance": 1.0},
    "mechanics": {"contact_model": "mechanics"},
}
"""Named contacts: the FME fields a setup's ``contact: NAME`` (or a command's
``--contact NAME``) sets. ``calibrated`` is the default; ``strict`` the thresholds model
unscaled, under which no person-like operator hooks; ``mechanics`` the contact derived
from the ribbon's beam mechanics and friction."""


class SetupError(ValueError):
    """A setup or needle file is malformed; the message names the file and the field."""


@dataclass(frozen=True)
class OpticsConfig:
    """Telecentric microscope, tilted camera and sensor geometry."""

    um_per_px: float = 2.3
    """Object-side pixel pitch: sensor pixel 3.45 um / magnification 1.5."""
    roi_px: int = 384
    """Side of the square region of interest, in pixels."""
    tilt_deg: float = 30.0
    """Angle between C's Z (optical axis) and R's Z, a rotation about R's X."""
    numerical_aperture: float = 0.039
    """Object-side NA; 0.039 gives DoF = lambda/NA^2 + e/(M NA) = 420 um."""
    wavelength_um: float = 0.55
    """Mean illumination wavelength, for the diffraction part of the PSF."""
    sensor_pixel_um: float = 3.45
    """Sensor pixel pitch e, used in the depth-of-field formula."""
    magnification: float = 1.5
    """Lens magnification M."""
    focus_offset_um: float = 0.0
    """Focal plane minus loop depth along C's Z (0: focused on the loop, as the paper)."""


@dataclass(frozen=True)
class IlluminationConfig:
    """Brightfield transmitted illumination."""

    brightness: float = 0.78
    """Mean background level as a fraction of the sensor's full scale."""
    color: tuple[float, float, float] = (1.0, 0.96, 0.88)
    """Relative RGB intensity of the lamp (warm halogen by default)."""
    vignetting: float = 0.22
    """Fractional intensity drop at the ROI corners (quadratic in radius)."""
    field_amplitude: float = 0.05
    """Amplitude of the slow random illumination field (fraction of brightness)."""
    field_scale_um: float = 500.0
    """Spatial scale of that field."""
    flicker: float = 0.004
    """Frame-to-frame relative lamp fluctuation (standard deviation)."""


@dataclass(frozen=True)
class SensorConfig:
    """Photon shot noise, read noise and 8-bit quantisation."""

    full_well_e: float = 9000.0
    """Electrons at full scale (sets the shot noise)."""
    read_noise_e: float = 14.0
    """Read noise, electrons RMS."""
    noise: bool = True
    """Disable only for optics measurements."""


@dataclass(frozen=True)
class BackgroundConfig:
    """What lies behind the electrode, on a horizontal plane below the loop."""

    kind: Literal["clear", "fabric"] = "clear"
    """clear: bright field with sparse debris; fabric: non-woven fibres."""
    depth_below_loop_um: float = 350.0
    """Height of the loop above the background plane (R's Z)."""
    color: tuple[float, float, float] = (0.35, 0.35, 0.35)
    """RGB absorbance of the background material (fibres or debris)."""
    fiber_count: int = 0
    """Fibres inside the field of view (fabric)."""
    fiber_diameter_um: float = 18.0
    """Mean fibre diameter (fabric)."""
    fiber_absorbance: float = 0.5
    """Peak absorbance of one fibre (fabric)."""
    tint_absorbance: float = 0.0
    """Uniform absorbance of the sheet itself (fabric base colour)."""
    debris_count: int = 6
    """Dark particles on the background plane."""
    debris_diameter_um: tuple[float, float] = (6.0, 30.0)
    """Range of debris diameters."""


@dataclass(frozen=True)
class FMEConfig:
    """Flexible microelectrode: thread, micro-loop, cantilever support and compliance."""

    loop_inner_diameter_um: float = 50.0
    """Inner diameter of the micro-loop (along the thread axis if the loop is oval)."""
    loop_outer_diameter_um: float = 90.0
    """Outer diameter of the loop's ring."""
    loop_aspect: float = 1.0
    """Loop width across the thread divided by its length along the thread (1: circle)."""
    thread_width_um: float = 60.0
    """Width of the thread ribbon."""
    neck_width_um: float = 40.0
    """Width where the thread joins the loop."""
    thread_curvature_per_mm: float = 0.4
    """In-plane curvature of the free thread (1/mm); the sign is random per scene."""
    free_length_um: float = 650.0
    """Thread length from the loop centre to the cantilever support."""
    thickness_um: float = 6.0
    """Polyimide thickness (along R's Z); sets the loop's contact band."""
    absorbance: float = 0.22
    """Absorbance of the polyimide body (partly transmissive)."""
    edge_absorbance: float = 0.65
    """Extra absorbance at the ribbon edges (refraction out of the aperture)."""
    edge_width_um: float = 3.0
    """Width of the darker edge band."""
    color: tuple[float, float, float] = (0.55, 0.8, 1.0)
    """RGB absorbance tint of polyimide (absorbs blue most: amber)."""
    texture_contrast: float = 0.25
    """Relative thickness variation of the polyimide (mottled texture)."""
    texture_scale_um: float = 20.0
    """Spatial scale of that texture."""
    trace_count: int = 3
    """Metal traces running along the thread."""
    trace_width_um: float = 3.0
    """Width of one trace."""
    trace_absorbance: float = 0.85
    """Absorbance of the gold traces."""
    support_width_um: float = 500.0
    """Width of the cantilever support holding the thread."""
    support_absorbance: float = 0.9
    """Absorbance of the support (silicon: nearly opaque)."""
    holder_angle_deg: float = 0.0
    """Rotation of the holder (thread direction) about R's Z, from R's +X."""
    holder_angle_jitter_deg: float = 5.0
    """Uniform random jitter added to the holder angle per scene."""
    contact_model: Literal["thresholds", "mechanics"] = "thresholds"
    """thresholds: the fixed slip/stick/drag thresholds below (every measured result);
    mechanics: stiffness and friction derived from the ribbon (``loop_mechanics.py``, the
    ``mechanics`` contact overlay; docs/simulator.md says why it is not the default)."""
    youngs_modulus_gpa: float = 2.5
    """Young's modulus of the polyimide (Kapton/PI-2611: 2.5-8.5 GPa)."""
    friction_coefficient: float = 0.3
    """Coulomb friction of polyimide on the steel needle (0.2-0.5 dry)."""
    bend_drag_um: float = 100.0
    """Drag of the loop, carried down with the needle, that counts as the FME bent with
    the needle tip (the paper's failure); also the push from above that bends it."""
    contact_tolerance: float = CALIBRATED_CONTACT_TOLERANCE
    """thresholds model: one factor on the four rim limits below (slip, stick, lateral,
    drag), the calibrated contact's single parameter (docs/simulator.md, "Calibration").
    1 is the ``strict`` contact. The push from above (``max_push_um``) is not scaled: it is
    not a graze of the rim."""
    slip_deflection_um: float = 6.5
    """thresholds model: lateral rim deflection below which the needle slides along the
    rim (times ``contact_tolerance``)."""
    stick_deflection_um: float = 7.5
    """thresholds model: deflection at which the rim sticks and is dragged along (times
    ``contact_tolerance``)."""
    max_lateral_deflection_um: float = 14.0
    """thresholds model: lateral deflection beyond which the loop is bent off (times
    ``contact_tolerance``)."""
    max_drag_um: float = 25.0
    """thresholds model: downward drag beyond which the FME is bent with the needle (times
    ``contact_tolerance``)."""
    max_push_um: float = 12.0
    """thresholds model: downward push from above beyond which the FME is bent."""


@dataclass(frozen=True)
class NeedleConfig:
    """Stepped micro-needle (axis along R's Z, tip pointing down)."""

    name: str = "demo"
    """Label recorded in episodes."""
    body_diameter_um: float = 100.0
    """Diameter of the needle body."""
    tip_length_um: float = 300.0
    """Length of the stepped tip, from the step to the point."""
    tip_diameter_um: float = 28.0
    """Diameter of the stepped tip (under 30 um)."""
    point_length_um: float = 30.0
    """Length of the conical point at the distal end."""
    absorbance: float = 0.95
    """Absorbance of the metal (nearly opaque)."""
    specular: float = 0.35
    """Relative brightening of the body's central specular stripe."""
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """RGB absorbance tint (neutral steel)."""


@dataclass(frozen=True)
class RegionConfig:
    """Where the loop centre appears in the image at the start of a rollout.

    Coordinates are in um in C's XY plane, relative to the ROI centre (image u right,
    v down); the loop always lies in the focal plane.
    """

    mode: Literal["uniform", "blocks"] = "uniform"
    """uniform: anywhere in the rectangle; blocks: one block per seed, in sequence."""
    center_um: tuple[float, float] = (0.0, 0.0)
    """Centre of the uniform rectangle."""
    half_extent_um: tuple[float, float] = (200.0, 150.0)
    """Half width and half height of the uniform rectangle."""
    blocks_um: tuple[tuple[float, float, float, float], ...] = ()
    """Blocks (x0, y0, x1, y1); block i is used for seeds i, i + n, ..."""


@dataclass(frozen=True)
class StartConfig:
    """Needle start: above the loop, tip in view, outside the depth of field."""

    height_min_um: float = 500.0
    """Least height of the tip above the loop (R's -Z)."""
    height_max_um: float = 2000.0
    """Greatest height of the tip above the loop."""
    fov_margin_um: float = 60.0
    """Least distance of the tip from the ROI border."""


@dataclass(frozen=True)
class EpisodeConfig:
    """Control loop and termination."""

    control_period_s: float = 0.15
    """One control cycle."""
    max_cycles: int = 400
    """Time limit (60 s at 150 ms)."""
    max_step_um: float = 120.0
    """Largest stage move per cycle and axis (stage speed limit)."""
    success_depth_um: float = 150.0
    """Tip length that must have passed the loop's mid-plane for success."""
    miss_depth_um: float = 100.0
    """Depth below the loop at which a tip outside the loop counts as a miss."""


@dataclass(frozen=True)
class SetupConfig:
    """One evaluation setup: a setup plus a seed fully determines a scene."""

    name: str = "standard"
    """Short identifier."""
    description: str = ""
    """One line for people."""
    optics: OpticsConfig = field(default_factory=OpticsConfig)
    illumination: IlluminationConfig = field(default_factory=IlluminationConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    background: BackgroundConfig = field(default_factory=BackgroundConfig)
    fme: FMEConfig = field(default_factory=FMEConfig)
    needle: NeedleConfig = field(default_factory=NeedleConfig)
    loop_region: RegionConfig = field(default_factory=RegionConfig)
    start: StartConfig = field(default_factory=StartConfig)
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)

    def replace(self, **changes: Any) -> SetupConfig:
        """A copy with top-level sections replaced (e.g. ``needle=...``)."""
        return dataclasses.replace(self, **changes)


# --- parsing --------------------------------------------------------------------------

_POSITIVE = {
    "um_per_px",
    "roi_px",
    "numerical_aperture",
    "wavelength_um",
    "sensor_pixel_um",
    "magnification",
    "brightness",
    "field_scale_um",
    "full_well_e",
    "fiber_diameter_um",
    "loop_inner_diameter_um",
    "loop_outer_diameter_um",
    "loop_aspect",
    "thread_width_um",
    "neck_width_um",
    "free_length_um",
    "thickness_um",
    "edge_width_um",
    "texture_scale_um",
    "trace_width_um",
    "support_width_um",
    "youngs_modulus_gpa",
    "bend_drag_um",
    "contact_tolerance",
    "slip_deflection_um",
    "stick_deflection_um",
    "max_lateral_deflection_um",
    "max_drag_um",
    "max_push_um",
    "body_diameter_um",
    "tip_length_um",
    "tip_diameter_um",
    "point_length_um",
    "height_min_um",
    "height_max_um",
    "control_period_s",
    "max_cycles",
    "max_step_um",
    "success_depth_um",
    "miss_depth_um",
}
_FRACTION = {
    "friction_coefficient",
    "absorbance",
    "edge_absorbance",
    "trace_absorbance",
    "support_absorbance",
    "fiber_absorbance",
    "tint_absorbance",
    "vignetting",
    "specular",
    "texture_contrast",
}


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(value: Any, tp: Any, where: str, source: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and convert it; raise SetupError."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise SetupError(f"{source}: field '{where}': expected a mapping, got {value!r}")
        return _build(tp, value, where, source)
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise SetupError(
                f"{source}: field '{where}': expected one of {list(choices)}, got {value!r}"
            )
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise SetupError(f"{source}: field '{where}': expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]", source) for i, v in enumerate(value))
        if len(value) != len(args):
            raise SetupError(
                f"{source}: field '{where}': expected a list of {len(args)} numbers, got {value!r}"
            )
        return tuple(
            _convert(v, a, f"{where}[{i}]", source)
            for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if origin in (typing.Union, types.UnionType):
        raise TypeError(f"unsupported annotation {tp}")
    if tp is bool:
        if not isinstance(value, bool):
            raise SetupError(f"{source}: field '{where}': expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SetupError(f"{source}: field '{where}': expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise SetupError(f"{source}: field '{where}': expected a number, got {value!r}")
        if value != value or value in (float("inf"), float("-inf")):
            raise SetupError(f"{source}: field '{where}': expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise SetupError(f"{source}: field '{where}': expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported annotation {_type_name(tp)}")


def _check_range(name: str, value: Any, where: str, source: str) -> None:
    if name in _POSITIVE and not value > 0:
        raise SetupError(f"{source}: field '{where}': expected a value > 0, got {value!r}")
    if name in _FRACTION and not 0.0 <= value <= 1.0:
        raise SetupError(f"{source}: field '{where}': expected a value in [0, 1], got {value!r}")
    if name == "color" and not all(0.0 <= c <= 1.0 for c in value):
        raise SetupError(f"{source}: field '{where}': expected values in [0, 1], got {value!r}")


def _build(cls: type, data: dict[str, Any], prefix: str, source: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        where = f"{prefix}.{key}" if prefix else str(key)
        if key not in names:
            raise SetupError(
                f"{source}: field '{where}': unknown field (expected one of {sorted(names)})"
            )
        converted = _convert(value, hints[key], where, source)
        _check_range(key, converted, where, source)
        kwargs[key] = converted
    return cls(**kwargs)


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def _resolve(name_or_path: str | Path) -> Path:
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml"):
        if not path.is_file():
            raise FileNotFoundError(f"setup file {path} does not exist")
        return path
    builtin = SETUP_DIR / f"{name_or_path}.yaml"
    if not builtin.is_file():
        choices = ", ".join(BUILTIN_SETUPS)
        raise FileNotFoundError(
            f"no setup named {name_or_path!r}: expected a built-in name ({choices}) "
            f"or a path to a .yaml file"
        )
    return builtin


def _read_raw(path: Path, chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    if path.resolve() in chain:
        raise SetupError(f"{path}: field 'inherits': circular inheritance")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise SetupError(f"{path}: not valid YAML: {err}") from err
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise SetupError(f"{path}: expected a mapping of fields at the top level")
    contact = data.pop("contact", None)
    if contact is not None:
        # The named contact's fields, under any fme fields the file sets beside it.
        data = _merge({"fme": contact_fields(contact, f"{path}: field 'contact'")}, data)
    parent = data.pop("inherits", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise SetupError(f"{path}: field 'inherits': expected a setup name or path")
    is_file = parent.endswith((".yaml", ".yml"))
    parent_path = _resolve(path.parent / parent if is_file else parent)
    return _merge(_read_raw(parent_path, (*chain, path.resolve())), data)


def contact_fields(name: str, where: str = "contact") -> dict[str, Any]:
    """The FME fields of the named contact (``CONTACTS``)."""
    if name not in CONTACTS:
        raise SetupError(f"{where}: expected one of {sorted(CONTACTS)}, got {name!r}")
    return dict(CONTACTS[name])


def load_setup(name_or_path: str | Path, contact: str | None = None) -> SetupConfig:
    """Load a built-in setup by name or a user's YAML file, with validation; ``contact``
    names a contact (``CONTACTS``) that replaces the setup's own."""
    path = _resolve(name_or_path)
    raw = _read_raw(path)
    if contact is not None:
        raw = _merge(raw, {"fme": contact_fields(contact, "--contact")})
    return _build(SetupConfig, raw, "", str(path))


def load_needle(name_or_path: str | Path) -> NeedleConfig:
    """Load a needle: ``demo`` (the demonstration needle), ``eval`` or a YAML file."""
    if str(name_or_path) == "demo":
        return NeedleConfig()
    path = _resolve(f"{name_or_path}_needle" if str(name_or_path) == "eval" else name_or_path)
    raw = _read_raw(path)
    return _build(NeedleConfig, raw, "", str(path))


def to_dict(config: Any) -> dict[str, Any]:
    """Plain nested dict of a config (tuples as lists), for JSON/YAML beside outputs."""

    def plain(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, tuple | list):
            return [plain(v) for v in value]
        return value

    return plain(dataclasses.asdict(config))
