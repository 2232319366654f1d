"""Architecture configuration of the MASt3R network (spec-mast3r-model.md §1).

Three ways in:

* :meth:`Mast3rConfig.official` — the ``MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric``
  architecture (ViT-L encoder, ViT-B decoders, catmlp+dpt heads, 24-d descriptors);
* :meth:`Mast3rConfig.from_dict` — a dict in the schema of the tiny fixture's ``config.json``
  (``constructor_kwargs`` with the reference constructor's argument names, plus
  ``dpt_overrides`` for the three DPT widths the reference hard-codes);
* :meth:`Mast3rConfig.from_constructor_string` — the constructor call a checkpoint stores in
  ``ckpt["args"].model``, parsed as a literal expression (never evaluated).
"""

from __future__ import annotations

import ast
import math
import re
from collections.abc import Mapping
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from sonar_mast3r.errors import ConfigError

#: (mode, lower bound, upper bound) of an output activation, e.g. ("exp", 1.0, inf).
ModeTriple = tuple[str, float, float]

_CONSTRUCTOR_NAMES = ("AsymmetricMASt3R",)
#: Reference constructor arguments that have no effect on inference and are accepted silently.
_IGNORED_KWARGS = frozenset({"freeze", "img_size", "landscape_only", "patch_embed_cls"})


class Mast3rConfig(BaseModel):
    """Hyper-parameters of :class:`~sonar_mast3r.models.mast3r.model.Mast3rNet`.

    Defaults are the official ViT-L/512 metric checkpoint; :meth:`setup` builds the network.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    enc_embed_dim: int = Field(1024, gt=0)
    enc_depth: int = Field(24, gt=0)
    enc_num_heads: int = Field(16, gt=0)
    dec_embed_dim: int = Field(768, gt=0)
    dec_depth: int = Field(12, ge=4)
    dec_num_heads: int = Field(12, gt=0)
    mlp_ratio: float = Field(4.0, gt=0)
    patch_size: int = Field(16, gt=0)
    rope_base: float = Field(100.0, gt=0)
    norm_eps: float = Field(1e-6, gt=0)
    norm_im2_in_dec: bool = True
    desc_dim: int = Field(24, gt=0)
    two_confs: bool = True
    depth_mode: ModeTriple = ("exp", -math.inf, math.inf)
    conf_mode: ModeTriple = ("exp", 1.0, math.inf)
    desc_conf_mode: ModeTriple = ("exp", 0.0, math.inf)
    desc_mode: Literal["norm"] = "norm"
    local_mlp_ratio: float = Field(4.0, gt=0)
    dpt_feature_dim: int = Field(256, gt=0)
    dpt_last_dim: int = Field(128, gt=0)
    dpt_layer_dims: tuple[int, int, int, int] = (96, 192, 384, 768)

    @field_validator("depth_mode")
    @classmethod
    def _check_depth_mode(cls, v: ModeTriple) -> ModeTriple:
        if v[0] not in ("exp", "square", "linear"):
            raise ValueError(f"depth mode {v[0]!r} not supported (exp, square, linear)")
        if (v[1], v[2]) != (-math.inf, math.inf):
            raise ValueError("bounded depth modes are not supported (the reference forbids them)")
        return v

    @field_validator("conf_mode", "desc_conf_mode")
    @classmethod
    def _check_conf_mode(cls, v: ModeTriple) -> ModeTriple:
        if v[0] not in ("exp", "sigmoid"):
            raise ValueError(f"confidence mode {v[0]!r} not supported (exp, sigmoid)")
        return v

    @model_validator(mode="after")
    def _check_heads(self) -> Mast3rConfig:
        for name, dim, heads in (
            ("enc", self.enc_embed_dim, self.enc_num_heads),
            ("dec", self.dec_embed_dim, self.dec_num_heads),
        ):
            if dim % heads:
                raise ValueError(f"{name}_embed_dim {dim} is not divisible by {heads} heads")
            if (dim // heads) % 4:
                raise ValueError(f"{name} head dim {dim // heads} must be divisible by 4 (RoPE-2D)")
        return self

    @property
    def hooks(self) -> tuple[int, int, int, int]:
        """Indices of the head-input list fed to the DPT (spec §9.1, integer floor division)."""
        L = self.dec_depth
        return (0, L * 2 // 4, L * 3 // 4, L)

    @classmethod
    def official(cls) -> Mast3rConfig:
        """The architecture of ``MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric``."""
        return cls()

    @classmethod
    def from_dict(cls, config: Mapping[str, Any]) -> Mast3rConfig:
        """Build from the fixture ``config.json`` schema (constructor_kwargs + dpt_overrides).

        A flat dict of this class's own field names is accepted too.
        """
        if not isinstance(config, Mapping):
            raise ConfigError(f"MASt3R config must be a dict, got {type(config).__name__}")
        if "constructor_kwargs" not in config and "dpt_overrides" not in config:
            return _validated(dict(config))
        fields = _fields_from_constructor_kwargs(dict(config.get("constructor_kwargs", {})))
        overrides = dict(config.get("dpt_overrides", {}) or {})
        for key in overrides:
            if key not in ("feature_dim", "last_dim", "layer_dims"):
                raise ConfigError(
                    f"unknown dpt_overrides key {key!r} (feature_dim, last_dim, layer_dims)"
                )
        if "feature_dim" in overrides:
            fields["dpt_feature_dim"] = overrides["feature_dim"]
        if "last_dim" in overrides:
            fields["dpt_last_dim"] = overrides["last_dim"]
        if "layer_dims" in overrides:
            fields["dpt_layer_dims"] = tuple(overrides["layer_dims"])
        return _validated(fields)

    @classmethod
    def from_constructor_string(cls, text: str) -> Mast3rConfig:
        """Parse a stored constructor call such as ``"AsymmetricMASt3R(enc_depth=24, ...)"``.

        Only literals (numbers, strings, tuples, lists, ``inf``) are accepted; nothing is
        evaluated, so a hostile string cannot run code.
        """
        try:
            tree = ast.parse(text.strip(), mode="eval")
        except SyntaxError as exc:
            raise ConfigError(
                f"checkpoint model string is not a constructor call: {text!r}"
            ) from exc
        call = tree.body
        if not (isinstance(call, ast.Call) and isinstance(call.func, ast.Name)):
            raise ConfigError(f"checkpoint model string is not a constructor call: {text!r}")
        if call.func.id not in _CONSTRUCTOR_NAMES:
            raise ConfigError(
                f"checkpoint was made for {call.func.id!r}; only {', '.join(_CONSTRUCTOR_NAMES)} "
                "(MASt3R) checkpoints are supported"
            )
        if call.args:
            raise ConfigError("checkpoint model string has positional arguments; expected keywords")
        kwargs = {kw.arg: _literal(kw.value, text) for kw in call.keywords if kw.arg is not None}
        return _validated(_fields_from_constructor_kwargs(kwargs))

    def setup(self) -> Any:
        """Build the network (random weights) described by this config."""
        from sonar_mast3r.models.mast3r.model import Mast3rNet

        return Mast3rNet(self)


def _validated(fields: dict[str, Any]) -> Mast3rConfig:
    try:
        return Mast3rConfig(**fields)
    except ValidationError as exc:
        raise ConfigError(f"invalid MASt3R config: {exc}") from exc
    except TypeError as exc:
        raise ConfigError(f"invalid MASt3R config: {exc}") from exc


def _inf(v: Any) -> Any:
    """Map the fixture's "inf"/"-inf" strings (and nested sequences) to floats."""
    if isinstance(v, str) and v.strip().lower() in ("inf", "+inf", "-inf", "infinity", "-infinity"):
        return float(v)
    if isinstance(v, list | tuple):
        return tuple(_inf(x) for x in v)
    return v


def _fields_from_constructor_kwargs(kw: dict[str, Any]) -> dict[str, Any]:
    """Translate reference constructor arguments into :class:`Mast3rConfig` fields."""
    kw = {k: _inf(v) for k, v in kw.items()}
    out: dict[str, Any] = {}
    pos_embed = kw.pop("pos_embed", "RoPE100")
    m = re.fullmatch(r"RoPE(\d+(?:\.\d+)?)", str(pos_embed))
    if not m:
        raise ConfigError(f"pos_embed {pos_embed!r} not supported (only RoPE<base>, e.g. RoPE100)")
    out["rope_base"] = float(m.group(1))
    head_type = kw.pop("head_type", "catmlp+dpt")
    if head_type != "catmlp+dpt":
        raise ConfigError(f"head_type {head_type!r} not supported (only 'catmlp+dpt')")
    output_mode = kw.pop("output_mode", "pts3d+desc24")
    m = re.fullmatch(r"pts3d\+desc(\d+)", str(output_mode))
    if not m:
        raise ConfigError(f"output_mode {output_mode!r} not supported (only 'pts3d+desc<d>')")
    out["desc_dim"] = int(m.group(1))
    patch_cls = kw.get("patch_embed_cls", "PatchEmbedDust3R")
    if patch_cls not in ("PatchEmbedDust3R", "ManyAR_PatchEmbed"):
        raise ConfigError(f"patch_embed_cls {patch_cls!r} not supported")
    if kw.get("landscape_only", False) not in (False, None) and patch_cls != "ManyAR_PatchEmbed":
        # The official loader forces landscape_only=False; the transposing path is not offered.
        raise ConfigError("landscape_only=True is not supported (the official loader uses False)")
    for key in list(kw):
        if key in _IGNORED_KWARGS:
            kw.pop(key)
    for key, value in kw.items():
        if key in Mast3rConfig.model_fields:
            out[key] = value
        else:
            raise ConfigError(f"unknown MASt3R constructor argument {key!r}")
    return out


def _literal(node: ast.AST, text: str) -> Any:
    """Evaluate a literal AST node; ``inf`` and ``-inf`` are the only names allowed."""
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, ast.Name) and node.id in ("inf", "nan"):
        return float(node.id)
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        v = _literal(node.operand, text)
        if not isinstance(v, int | float):
            raise ConfigError(f"non-numeric operand in checkpoint model string: {text!r}")
        return -v if isinstance(node.op, ast.USub) else v
    if isinstance(node, ast.Tuple | ast.List):
        return tuple(_literal(e, text) for e in node.elts)
    raise ConfigError(
        f"checkpoint model string holds a non-literal argument: {ast.dump(node)[:80]}"
    )
