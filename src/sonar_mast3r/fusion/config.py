"""Typed configuration of the fusion pipeline; every threshold carries the paper's symbol.

Defaults: spec-mast3r-slam §10.1 (``matching.*``, ``local_opt.*``) and the paper (τ_i, τ_c,
τ_q, τ_k, τ_r, τ_f). The paper reports that stricter confidence thresholds than MASt3R-SLAM's work
better with external poses; the values below were calibrated on simulated data as described in
``docs/fusion.md`` ("Calibrating the thresholds"). YAML presets live in
``sonar_mast3r/configs/fusion*.yaml``; :func:`load_fusion_config` reads one (``inherit:`` allowed).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from sonar_mast3r.errors import ConfigError, validation_problems, yaml_problem
from sonar_mast3r.fusion.refine import DepthRefineConfig
from sonar_mast3r.optical.rectify import RectifyConfig

if TYPE_CHECKING:
    from sonar_mast3r.fusion.pipeline import AcousticDepth, Pipeline
    from sonar_mast3r.models.base import PointmapModel


class _Cfg(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ThresholdConfig(_Cfg):
    """The paper's thresholds (symbol in the field description)."""

    tau_i: float = Field(6.0, gt=0, description="τ_i: init when max(C_ii) > τ_i")
    tau_c: float = Field(1.5, ge=0, description="τ_c: pointmap confidence gate of Ω_M' (C_k, C_f)")
    tau_q: float = Field(2.0, ge=0, description="τ_q: match confidence gate sqrt(Q_f Q_k) of Ω_M'")
    tau_k: float = Field(
        0.333, gt=0, le=1, description="τ_k: new keyframe when min(α_match, α_unique) < τ_k"
    )
    tau_r: float = Field(0.05, ge=0, le=1, description="τ_r (< τ_k): recovery when α_match < τ_r")
    tau_f: float = Field(0.1, ge=0, le=1, description="τ_f: graph edge when match fraction > τ_f")

    @model_validator(mode="after")
    def _order(self) -> ThresholdConfig:
        if not self.tau_r < self.tau_k:
            raise ValueError(f"tau_r ({self.tau_r}) must be smaller than tau_k ({self.tau_k})")
        return self


class ScaleConfig(_Cfg):
    """Acoustic scale s_m (RANSAC over Ω_D') and pointmap refinement s_p."""

    ransac_rel_thresh: float = Field(
        0.05, gt=0, lt=1, description="RANSAC inlier: |s D_O − D_A| < thresh · D_A"
    )
    ransac_iterations: int = Field(128, gt=0)
    ransac_max_eval: int = Field(20000, gt=0, description="pixels scoring each hypothesis")
    min_pixels: int = Field(100, gt=0, description="fewer Ω_D' pixels: s_m invalid")
    min_inlier_ratio: float = Field(0.2, ge=0, le=1, description="lower: s_m invalid")
    refine_mode: Literal["pointmap", "paper"] = Field(
        "pointmap",
        description="s_p: 'pointmap' ||X_k − T_kf(s X_f)||², 'paper' ||X_k − s T_kf X_f||²",
    )
    refine_estimator: Literal["least_squares", "median"] = Field(
        "least_squares",
        description="s_p: the paper's least squares, or the median distance ratio (unbiased "
        "by depth noise; fusion.scale.refine_scale)",
    )
    min_matches: int = Field(50, gt=0, description="fewer Ω_M' matches: s_p = 1")
    sp_range: tuple[float, float] = Field(
        (0.5, 2.0), description="an s_p outside this range is rejected (set to 1)"
    )
    max_range: float | None = Field(None, gt=0, description="acoustic render max ray length")
    acoustic_stride: int = Field(
        1, ge=1, description="render D_A (and fit s_m) on every k-th pixel in u and v only"
    )
    subvoxel: bool = Field(False, description="acoustic render: sub-voxel entry depth")
    acoustic_surface: Literal["occupancy", "ratio"] = Field(
        "ratio",
        description="D_A from the first occupied voxel (paper) or the first crossing of "
        "ratio_level in the occupancy-ratio field (less biased; docs/fusion.md)",
    )
    ratio_level: float = Field(0.95, gt=0, le=1, description="occ/obs level of the ratio surface")

    @model_validator(mode="after")
    def _sp_range(self) -> ScaleConfig:
        lo, hi = self.sp_range
        if not 0 < lo <= 1 <= hi:  # s_p = 1 (no refinement) must be admissible
            raise ValueError(f"sp_range must satisfy 0 < low <= 1 <= high, got {self.sp_range}")
        return self


class MatchingConfig(_Cfg):
    """Projective matching (spec §5.5) plus the query stride (CPU speed)."""

    max_iter: int = Field(10, gt=0)
    lambda_init: float = Field(1e-8, gt=0)
    convergence_thresh: float = Field(1e-6, gt=0)
    dist_thresh: float = Field(
        0.05, gt=0, description="metres: matching runs on metric (s_m-scaled) pointmaps"
    )
    radius: int = Field(3, ge=0)
    dilation_max: int = Field(5, ge=1)
    query_stride: int = Field(
        2, ge=1, description="match every k-th pixel of the keyframe in u and v (1 = all)"
    )
    jacobian: Literal["bilinear", "scharr"] = Field(
        "bilinear",
        description="LM Jacobian: of the bilinear ray interpolant (fast) or sampled Scharr "
        "gradients (spec §5.5)",
    )
    freeze_step: float = Field(
        1e-3, ge=0, description="pixels: converged points whose last step was smaller stop early"
    )


class GraphConfig(_Cfg):
    """Backend (spec §8, §10.1 ``local_opt``) and the alignment X."""

    max_iters: int = Field(10, gt=0)
    delta_norm: float = Field(1e-8, gt=0)
    sigma_ray: float = Field(0.003, gt=0)
    sigma_dist: float = Field(10.0, gt=0)
    huber: float = Field(1.345, gt=0)
    edge_candidates: int = Field(
        3, ge=0, description="besides the previous keyframe, the k nearest keyframes by arm pose"
    )
    candidate_max_distance: float = Field(0.5, gt=0, description="metres between camera centres")
    candidate_max_angle_deg: float = Field(60.0, gt=0, le=180)
    block_dtype: Literal["float32", "float64"] = Field(
        "float32", description="per-point residuals and Jacobians (the system is float64)"
    )
    world_poses: Literal["aligned", "arm"] = Field(
        "aligned",
        description="aligned: X_c T̃_k, the optimised keyframes aligned to the arm (the paper); "
        "arm: the arm's rotation and camera centre with the scale of X_c T̃_k",
    )
    align_with_scale: bool = Field(
        False, description="X as Sim(3) (arm sets the scale) instead of rigid (sonar sets it)"
    )
    align_min_extent: float = Field(
        0.1,
        gt=0,
        description="metres: a component whose arm camera centres span less borrows the scale "
        "of the longer ones (align_with_scale)",
    )


class KeyframeConfig(_Cfg):
    filtering_mode: Literal["weighted_pointmap", "recent", "first"] = "weighted_pointmap"
    export_conf: float = Field(1.5, ge=0, description="points with C̄ > this go to the map")
    update_floor: float | None = Field(
        None,
        ge=0,
        description="weighted_pointmap weighs an observation by C - this (None: by C, the "
        "spec); 1 for the stereo backend, whose C = 1 pixels carry no depth (docs/fusion.md)",
    )
    keyframe_scale: Literal["refined", "acoustic"] = Field(
        "refined",
        description="a new keyframe's pointmap: s_m s_p X_ff (refined to the reference "
        "keyframe's scale, so scales chain) or s_m X_ff (the acoustic scale alone; docs/fusion.md)",
    )
    free_space_margin: float | None = Field(
        None,
        gt=0,
        description="a map point that other keyframes (free_space_judges, free_space_votes) "
        "saw through by more than this [m] is left out (null: keep every point; docs/fusion.md)",
    )
    free_space_judges: Literal["nearer", "all"] = Field(
        "nearer",
        description="who judges a map point for free_space_margin: the other keyframes that "
        "see it from no farther away (nearer) or all other keyframes (all)",
    )
    free_space_votes: int = Field(
        1, ge=1, description="keyframes that must have seen through a map point to drop it"
    )
    depth_edge_rel: float | None = Field(
        None,
        gt=0,
        description="a map pixel whose depth differs from the pixel depth_edge_radius away "
        "(left, right, up or down) by more than this fraction of its own is left out: it "
        "straddles a depth edge (null: keep them; docs/fusion.md)",
    )
    depth_edge_radius: int = Field(
        3, ge=1, description="pixels to the neighbours that depth_edge_rel compares"
    )
    recovery_window: int = Field(10, gt=0, description="recent frames searched in recovery")
    init_min_baseline: float = Field(
        0.05,
        ge=0,
        description="metres: a backend that needs a baseline initializes against the latest "
        "earlier frame at least this far away (consecutive 10 Hz frames are mm apart)",
    )
    init_history: int = Field(15, gt=0, description="earlier init frames kept as partners")
    track_min_baseline: float = Field(
        0.0,
        ge=0,
        description="metres: a backend that needs a baseline skips (drops, with a note) frames "
        "closer than this to their reference; 0 = off (MASt3R ignores it)",
    )
    color_correction: Literal["equalize", "clahe", "none"] = "equalize"


class FallbackConfig(_Cfg):
    """The acoustic fallback (paper: the acoustic model when the optics fail, > 12 NTU)."""

    mode: Literal["acoustic", "none"] = Field(
        "acoustic",
        description="'acoustic': when the optical map has fewer than min_points points, "
        "reconstruction.ply is the acoustic grid's surface coloured from the camera frames",
    )
    min_points: int = Field(100, ge=0, description="optical map points below which it applies")
    surface_spacing: float = Field(0.01, gt=0, description="metres between acoustic points")
    fill_distance: float | None = Field(
        0.10,
        gt=0,
        description="with mode 'acoustic' and an optical map: acoustic surface points farther "
        "than this [m] from every optical point are added to the map (what the camera did not "
        "see); two 5 cm voxels, the acoustic surface's own error around small objects; null: "
        "the optical map alone",
    )
    fill_free_margin: float | None = Field(
        0.05,
        gt=0,
        description="fill points that a keyframe's confident depth lies more than this [m] "
        "beyond are left out: the camera saw through them (null: keep every fill point)",
    )


class FusionConfig(_Cfg):
    """Everything the pipeline needs; ``setup()`` builds a :class:`Pipeline`."""

    thresholds: ThresholdConfig = Field(default_factory=ThresholdConfig)
    scale: ScaleConfig = Field(default_factory=ScaleConfig)
    matching: MatchingConfig = Field(default_factory=MatchingConfig)
    graph: GraphConfig = Field(default_factory=GraphConfig)
    keyframes: KeyframeConfig = Field(default_factory=KeyframeConfig)
    rectify: RectifyConfig = Field(default_factory=RectifyConfig)
    fallback: FallbackConfig = Field(default_factory=FallbackConfig)
    refine: DepthRefineConfig = Field(default_factory=DepthRefineConfig)
    seed: int = 0

    def setup(
        self,
        model: PointmapModel,
        acoustic_depth: AcousticDepth,
        camera: Any,
        *,
        device: str | None = None,
    ) -> Pipeline:
        """Build the streaming pipeline for a source ``camera`` (fisheye or pinhole model)."""
        from sonar_mast3r.fusion.pipeline import Pipeline

        return Pipeline(self, model, acoustic_depth, camera, device=device)


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _read_yaml(path: Path, depth: int = 0) -> dict:
    if depth > 8:
        raise ConfigError(f"{path}: 'inherit' chain too deep")
    if not path.is_file():
        raise ConfigError(f"{path}: fusion config file not found")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {yaml_problem(exc)}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a UTF-8 text file ({exc.reason})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    parent = data.pop("inherit", None)
    if parent is not None and not isinstance(parent, str):
        raise ConfigError(
            f"{path}: 'inherit' must be a file path or preset name, got {type(parent).__name__}"
        )
    if parent:
        p = Path(parent)
        if not p.is_absolute():
            p = path.parent / p
        # a user's file may inherit a packaged preset by name: "fusion_stereo(.yaml)"
        packaged = preset_path(Path(str(parent)).stem)
        if not p.is_file() and Path(str(parent)).parent == Path(".") and packaged.is_file():
            p = packaged
        data = _merge(_read_yaml(p, depth + 1), data)
    return data


def preset_path(name: str) -> Path:
    """Path of a packaged preset (``"fusion"``, ``"fusion_realtime_cpu"``, ...)."""
    return Path(__file__).resolve().parents[1] / "configs" / f"{name}.yaml"


def resolve_fusion_config(name_or_path: str | Path) -> Path:
    """The file of a fusion config given as a path or as a packaged preset name.

    Raises:
        ConfigError: neither a file nor a packaged preset.
    """
    p = Path(name_or_path)
    if p.is_file():
        return p.resolve()
    if preset_path(str(name_or_path)).is_file():
        return preset_path(str(name_or_path))
    raise ConfigError(
        f"fusion config {str(name_or_path)!r}: no such file and no packaged preset "
        "(fusion, fusion_realtime_cpu, fusion_stereo)"
    )


def load_fusion_config(path: str | Path | None = None, **overrides: Any) -> FusionConfig:
    """Read a YAML preset (default: the packaged ``fusion.yaml``) into a :class:`FusionConfig`.

    A value that is not a file path but a preset name (``fusion_realtime_cpu``) is looked up in
    ``sonar_mast3r/configs``. Unknown keys and out-of-range values raise :class:`ConfigError`.
    """
    p = preset_path("fusion") if path is None else resolve_fusion_config(path)
    data = _merge(_read_yaml(p), overrides)
    try:
        return FusionConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{p}: invalid fusion config: {validation_problems(exc)}") from None
