"""Typed configuration of the simulator (``docs/spec-simulator.md``, section 9).

Every number the spec marks as an *assumption* is a key here with the spec's default, so a user
with better knowledge of the real rig can change it in a YAML file. Angles are degrees in the
configuration and radians in the code.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from sonar_mast3r.errors import ConfigError, yaml_problem

#: Turbidity of the paper's eight recordings A..H in NTU (A is "< 0.5"; we use 0.5).
PRESET_NTU: dict[str, float] = {
    "A": 0.5,
    "B": 0.83,
    "C": 2.61,
    "D": 3.92,
    "E": 5.41,
    "F": 7.84,
    "G": 11.31,
    "H": 12.39,
}


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class WaterConfig(_Model):
    """NTU -> inherent optical properties (spec section 2.2)."""

    ntu: float = Field(0.5, ge=0.0, le=200.0)
    kappa_b: float = Field(1.2, gt=0.0, description="b_p(550) per NTU, 1/m/NTU (band 1.0-1.5)")
    gamma: float = Field(0.5, description="spectral slope of particle scattering")
    bstar_p: float = Field(0.5, gt=0.0, description="mass-specific scattering, m^2/g")
    astar_nap443: float = Field(0.04, ge=0.0, description="mass-specific NAP absorption at 443 nm")
    s_nap: float = Field(0.0123, description="NAP absorption spectral slope, 1/nm")
    a_w: tuple[float, float, float] = Field(
        (0.26, 0.043, 0.010), description="pure-water absorption per band (R, G, B), 1/m"
    )
    hg_g: float = Field(0.92, gt=-1.0, lt=1.0, description="Henyey-Greenstein asymmetry")
    bb_ratio: float = Field(0.018, ge=0.0, description="b_b / b_p")


class OpticsConfig(_Model):
    """Image-formation knobs (spec section 2.1)."""

    bands_nm: tuple[float, float, float] = (610.0, 530.0, 460.0)
    eta: float = Field(0.6, ge=0.0, le=1.0, description="fraction of scattering kept in the beam")
    theta_fs: float = Field(0.05, ge=0.0, description="forward-scatter lobe, rad")
    fs_slabs_m: tuple[float, ...] = (0.35, 0.6, 1.0)
    backscatter_lut_grid: tuple[int, int] = (64, 48)
    backscatter_lut_ranges: int = 128


class LampConfig(_Model):
    """Lamps on the wrist beside the lens (camera frame offsets, metres)."""

    offsets_m: tuple[tuple[float, float, float], ...] = ((-0.12, 0.0, 0.0), (0.12, 0.0, 0.0))
    beam_exponent: float = Field(2.0, ge=0.0, description="P(psi) = cos^m psi")
    rgb: tuple[float, float, float] = (0.8, 0.95, 1.0)


class AmbientConfig(_Model):
    """Weak room light from above, relative to the lamp irradiance at 0.5 m in clear water."""

    level: float = Field(0.05, ge=0.0)
    mu0: float = Field(1.0, gt=0.0)


class SensorConfig(_Model):
    full_well: float = 10000.0
    read_noise: float = 3.0
    prnu: float = 0.01
    adc_bits: int = 10
    jpeg_quality: int = Field(85, ge=0, le=100, description="0 disables JPEG compression")
    awb_clamp: float = Field(0.15, ge=0.0, le=1.0, description="gray-world AWB gain limit")
    ref_electrons: float = Field(
        5000.0, description="electrons from a rho=0.3 card at 0.5 m in clear water at 10 ms"
    )


class ExposureConfig(_Model):
    target: float = Field(0.05, gt=0.0, lt=1.0, description="mean green (linear) aimed at")
    t_min_ms: float = 0.1
    t_max_ms: float = 30.0
    gain_max: float = 16.0
    adapt: float = Field(0.5, ge=0.0, le=1.0, description="exponent of the AE update")


class TurbidGap(_Model):
    """Camera frames ``[start, stop)`` rendered at another turbidity (e.g. a sediment plume)."""

    start: int = Field(ge=0)
    stop: int = Field(ge=0)
    ntu: float = Field(ge=0.0)


class CameraConfig(_Model):
    """Fisheye camera (spec section 3)."""

    preset: Literal["fisheye140", "fisheye150", "equidistant140", "equisolid140"] = "fisheye140"
    native_width: int = 1600
    native_height: int = 1200
    width: int = Field(512, ge=16, le=4096)
    height: int = Field(384, ge=12, le=4096)
    vignetting_exp: float = 1.5
    gamma_srgb: bool = True
    sensor: SensorConfig = SensorConfig()
    exposure: ExposureConfig = ExposureConfig()
    motion_blur_subframes: int = Field(1, ge=1, le=8, description="sub-poses per exposure")
    exposure_time_s: float = Field(0.03, ge=0.0, description="shutter time for motion blur")
    turbid_gaps: tuple[TurbidGap, ...] = ()


class SonarNoiseConfig(_Model):
    add_sigma: float = Field(0.08, ge=0.0, description="additive Rayleigh noise (rel. floor)")
    mult_sigma: float = Field(0.0, ge=0.0)
    k_nu_floor: float = Field(4.0, gt=0.0, description="K-distribution shape (floor)")
    k_nu_object: float = Field(20.0, gt=0.0)


class SonarConfig(_Model):
    """Oculus M3000d at 1.2 MHz (spec section 4)."""

    freq_hz: float = 1.2e6
    sound_speed: float = 1482.0
    n_beams: int = Field(512, ge=8)
    n_ranges: int = Field(398, ge=8)
    hfov_deg: float = Field(130.0, gt=0.0, lt=180.0)
    vfov_deg: float = Field(20.0, gt=0.0, lt=90.0)
    min_range_m: float = 0.1
    max_range_m: float = Field(2.0, gt=0.0)
    el_rays: int = Field(64, ge=1)
    el_span_deg: float = 30.0
    az_subrays: int = Field(2, ge=1)
    az_beamwidth_deg: float = 0.6
    sidelobe_db: float = -25.0
    sidelobe_span_deg: float = 10.0
    range_psf_bins: float = 0.6
    cos_exponent: float = 1.0
    splat: int = Field(4, ge=1, le=16, description="sub-scatterers per ray footprint")
    absorption_db_m: float = 0.32
    gain: float = 10.0
    gamma: float = 0.5
    floor_level_at_1m: float = Field(60.0, description="8-bit value of the floor at 1 m")
    nearfield_amp: float = Field(0.0005, ge=0.0, description="ring-down level re I_ref")
    nearfield_r0: float = 0.03
    nearfield_decay_m: float = 0.02
    noise: SonarNoiseConfig = SonarNoiseConfig()


class PoseConfig(_Model):
    """Pose as ``xyz`` (metres) and ``rpy_deg`` (roll, pitch, yaw about x, y, z; R = Rz Ry Rx)."""

    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)


class RigConfig(_Model):
    """Sensors on the wrist (spec section 3.3; wrist frame x forward, z down).

    ``T_wrist_cam.rpy_deg`` takes wrist-forward onto the optical axis (pitch 60 deg down = 30 deg
    off vertical); the fixed OpenCV axis permutation (image x along wrist y) is applied on top.
    """

    T_wrist_cam: PoseConfig = PoseConfig(xyz=(0.05, 0.08, 0.0), rpy_deg=(0.0, 60.0, 0.0))
    T_wrist_sonar: PoseConfig = PoseConfig(xyz=(0.10, 0.0, -0.05))
    calib_perturb_pos_m: float = 0.002
    calib_perturb_rot_deg: float = 0.3


class PoseNoiseConfig(_Model):
    """SE(3) manipulator pose noise (spec section 6.5 fallback): white + Ornstein-Uhlenbeck."""

    enabled: bool = True
    white_pos_m: float = 0.0015
    white_rot_deg: float = 0.1
    ou_pos_m: float = 0.004
    ou_rot_deg: float = 0.25
    ou_tau_s: float = 5.0


class TimingConfig(_Model):
    """Logged-stamp model (spec section 6.4); frames carry logged stamps and the pose read then."""

    cam_latency_s: float = 0.06
    cam_jitter_s: float = 0.005
    sonar_latency_s: float = 0.005
    sonar_jitter_s: float = 0.001
    rate_hz: float = 10.0


class SweepConfig(_Model):
    """Fast low-profile sonar sweep (spec section 6.2)."""

    duration_s: float = 20.0
    pivot_m: tuple[float, float, float] = (-0.60, 0.0, 0.55)
    yaw_amp_deg: float = 45.0
    yaw_period_s: float = 10.0
    tilt_deg: float = -30.0
    tilt_amp_deg: float = 8.0
    tilt_period_s: float = 3.3
    drift_amp_m: float = 0.15
    drift_period_s: float = 20.0


class ObjectCentricConfig(_Model):
    """Slow camera pass visiting every object (spec section 6.3)."""

    d_start: float = 0.8
    d_end: float = 0.3
    approach_s: float = 12.0
    dwell_s: float = 1.0
    orbit_deg: float = 15.0
    orbit_period_s: float = 12.0
    transit_mps: float = 0.10
    off_vertical_deg: float = 30.0
    arm_base_m: tuple[float, float, float] = (-0.80, 0.0, 1.25)
    objects: tuple[str, ...] | None = Field(None, description="visit only these (default all)")


class TrajectoryConfig(_Model):
    sweep: SweepConfig = SweepConfig()
    object_centric: ObjectCentricConfig = ObjectCentricConfig()


class SceneConfig(_Model):
    """Tank, floor and objects (spec section 5)."""

    layout: Literal["default", "random"] = "default"
    tank_radius_m: float = 1.05
    water_depth_m: float = 1.5
    floor_cell_m: float = Field(0.006, gt=0.001, le=0.05)
    floor_rms_m: float = 0.008
    texture_px: int = Field(1024, ge=64, le=4096)
    stick_pipe_as_diameter: bool = Field(True, description="decisions.md: sizes are diameters")
    objects: tuple[str, ...] | None = Field(None, description="subset of objects (default all)")


class GroundTruthConfig(_Model):
    voxel_size_m: float = Field(0.01, gt=0.0)
    roi_min: tuple[float, float, float] = (-0.45, -0.7, -0.05)
    roi_max: tuple[float, float, float] = (0.85, 0.7, 0.6)
    camera_depth: bool = True


class SimConfig(_Model):
    """Full simulator configuration; :meth:`setup` builds the :class:`~.simulate.Simulator`."""

    name: str = "sim"
    seed: int = 0
    camera_frames: int | None = Field(
        None, ge=0, description="None = the trajectory's own length at 10 Hz"
    )
    sonar_frames: int | None = Field(None, ge=0)
    water: WaterConfig = WaterConfig()
    optics: OpticsConfig = OpticsConfig()
    lamp: LampConfig = LampConfig()
    ambient: AmbientConfig = AmbientConfig()
    camera: CameraConfig = CameraConfig()
    sonar: SonarConfig = SonarConfig()
    rig: RigConfig = RigConfig()
    pose_noise: PoseNoiseConfig = PoseNoiseConfig()
    timing: TimingConfig = TimingConfig()
    trajectory: TrajectoryConfig = TrajectoryConfig()
    scene: SceneConfig = SceneConfig()
    ground_truth: GroundTruthConfig = GroundTruthConfig()
    workers: int = Field(2, ge=1, le=64, description="threads rendering frames in parallel")

    @field_validator("name")
    @classmethod
    def _name_ok(cls, v: str) -> str:
        if not v or "/" in v:
            raise ValueError("name must be non-empty and contain no '/'")
        return v

    def with_updates(self, **dotted: object) -> SimConfig:
        """A copy with keys given as ``"water.ntu"=3.0`` style dotted paths replaced."""
        data = self.model_dump()
        for key, value in dotted.items():
            node = data
            parts = key.split(".")
            for p in parts[:-1]:
                if p not in node or not isinstance(node[p], dict):
                    raise ConfigError(f"unknown simulator config key {key!r}")
                node = node[p]
            if parts[-1] not in node:
                raise ConfigError(f"unknown simulator config key {key!r}")
            node[parts[-1]] = value
        return _validate(data, "<updates>")

    def setup(self):
        """Build the simulator for this configuration."""
        from sonar_mast3r.sim.simulate import Simulator

        return Simulator(self)


def preset_ntu(preset: str) -> float:
    """NTU of a paper preset ``"A"``..``"H"`` (case-insensitive)."""
    key = preset.strip().upper()
    if key not in PRESET_NTU:
        raise ConfigError(f"unknown turbidity preset {preset!r}; choose one of A..H")
    return PRESET_NTU[key]


def _validate(data: dict, source: str) -> SimConfig:
    try:
        return SimConfig.model_validate(data)
    except ValidationError as exc:
        lines = [f"  {'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()]
        raise ConfigError(f"invalid simulator config {source}:\n" + "\n".join(lines)) from None


def load_config(path: str | Path | None = None, **overrides: object) -> SimConfig:
    """Read a YAML config and apply dotted-key overrides (``{"water.ntu": 3.0}``).

    ``path``: a file, or the name of a packaged preset (``"default"``, ``"tiny"`` ->
    ``configs/sim_<name>.yaml``); ``None`` is ``"default"``.
    """
    name = "default" if path is None else str(path)
    if path is None or ("/" not in name and not name.endswith((".yaml", ".yml"))):
        from importlib.resources import files

        res = files("sonar_mast3r") / "configs" / f"sim_{name}.yaml"
        if not res.is_file():
            raise ConfigError(f"no packaged simulator config {name!r} (try 'default', 'tiny')")
        text = res.read_text()
        source = f"sim_{name}.yaml"
    else:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"simulator config {p} not found")
        try:
            text = p.read_text(encoding="utf-8")
        except UnicodeDecodeError as exc:
            raise ConfigError(
                f"simulator config {p}: not a UTF-8 text file ({exc.reason})"
            ) from None
        source = str(p)
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: not valid YAML: {yaml_problem(exc)}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping at the top level")
    cfg = _validate(data, source)
    return cfg.with_updates(**overrides) if overrides else cfg
