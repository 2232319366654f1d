"""The MASt3R two-view network (spec-mast3r-model.md §4-§10) and :func:`load_model`.

Siamese ViT encoder with RoPE-2D, two cross-attending decoders (one per view) and one
catmlp+dpt head per view. Both heads' points are in view 1's camera frame (OpenCV axes).

Typical use::

    model = load_model("MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth", device="cuda")
    out1, out2 = model.forward_pair(img1, img2)        # (B, 3, H, W) in [-1, 1]
    enc_k = model.encode(keyframe)                     # cache once ...
    out_f, out_k = model.decode_pair(model.encode(frame), enc_k)  # ... decode many times
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from sonar_mast3r.errors import CheckpointError
from sonar_mast3r.models.mast3r.blocks import DecoderBlock, EncoderBlock
from sonar_mast3r.models.mast3r.config import Mast3rConfig
from sonar_mast3r.models.mast3r.heads import CatMlpDptHead, HeadOutput
from sonar_mast3r.models.mast3r.rope import patch_positions, rope_tables


@dataclass
class EncoderOutput:
    """Cached encoder state of a batch of images (the tracking cache, spec §11).

    Attributes:
        feat: (B, N, C_enc) tokens after ``enc_norm``, row-major over the patch grid.
        pos: (B, N, 2) int64 (y, x) patch indices.
        hw: (H, W) image size in pixels.
    """

    feat: torch.Tensor
    pos: torch.Tensor
    hw: tuple[int, int]

    @property
    def batch(self) -> int:
        return self.feat.shape[0]

    def __getitem__(self, b: int | slice) -> EncoderOutput:
        """Select batch element(s), keeping the batch dimension."""
        sl = slice(b, b + 1) if isinstance(b, int) else b
        return EncoderOutput(self.feat[sl], self.pos[sl], self.hw)

    def expand(self, batch: int) -> EncoderOutput:
        """Broadcast a batch-1 encoding to ``batch`` elements (no copy)."""
        if self.batch == batch:
            return self
        if self.batch != 1:
            raise ValueError(f"cannot broadcast an encoding of batch {self.batch} to {batch}")
        return EncoderOutput(
            self.feat.expand(batch, -1, -1), self.pos.expand(batch, -1, -1), self.hw
        )


@dataclass
class SymmetricPrediction:
    """MASt3R-SLAM-style symmetric stacks, order [ii, ji, jj, ij] along dim 0.

    For batch size B each stack concatenates four (B, ...) blocks, so ``X`` is
    (4·B, H, W, 3) (``X.view(4, B, H, W, 3)`` separates them): ii = i's points in i's
    frame, ji = j's points in i's frame, jj = j's points in j's frame, ij = i's points in
    j's frame. ``C`` and ``Q`` are (4·B, H, W), ``D`` is (4·B, H, W, d).
    """

    X: torch.Tensor
    C: torch.Tensor
    D: torch.Tensor
    Q: torch.Tensor


class PatchEmbed(nn.Module):
    """Non-overlapping 16×16 patch convolution, flattened row-major (spec §4)."""

    def __init__(self, dim: int, patch_size: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(3, dim, patch_size, stride=patch_size)

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (B, N, C)."""
        return self.proj(img).flatten(2).transpose(1, 2)


class Mast3rNet(nn.Module):
    """MASt3R network with checkpoint-compatible parameter names (spec §12)."""

    def __init__(self, config: Mast3rConfig | None = None) -> None:
        super().__init__()
        cfg = config or Mast3rConfig.official()
        self.config = cfg
        eps = cfg.norm_eps
        self.mask_token = nn.Parameter(torch.zeros(1, 1, cfg.dec_embed_dim))  # unused
        self.patch_embed = PatchEmbed(cfg.enc_embed_dim, cfg.patch_size)
        self.enc_blocks = nn.ModuleList(
            EncoderBlock(cfg.enc_embed_dim, cfg.enc_num_heads, cfg.mlp_ratio, eps)
            for _ in range(cfg.enc_depth)
        )
        self.enc_norm = nn.LayerNorm(cfg.enc_embed_dim, eps=eps)
        self.decoder_embed = nn.Linear(cfg.enc_embed_dim, cfg.dec_embed_dim)

        def dec_stack() -> nn.ModuleList:
            return nn.ModuleList(
                DecoderBlock(
                    cfg.dec_embed_dim, cfg.dec_num_heads, cfg.mlp_ratio, eps, cfg.norm_im2_in_dec
                )
                for _ in range(cfg.dec_depth)
            )

        self.dec_blocks = dec_stack()
        self.dec_norm = nn.LayerNorm(cfg.dec_embed_dim, eps=eps)
        self.dec_blocks2 = dec_stack()
        self.downstream_head1 = CatMlpDptHead(cfg)
        self.downstream_head2 = CatMlpDptHead(cfg)

    def use_channels_last(self, enabled: bool = True) -> Mast3rNet:
        """Run the DPT convolutions in channels-last layout (faster oneDNN convs on CPU).

        Numerically equivalent up to float rounding (different conv kernels).
        """
        fmt = torch.channels_last if enabled else torch.contiguous_format
        for head in (self.downstream_head1, self.downstream_head2):
            head.dpt.to(memory_format=fmt)
            head.dpt.memory_format = fmt
        return self

    # ------------------------------------------------------------------ encoder
    def encode(self, img: torch.Tensor) -> EncoderOutput:
        """Encode images (B, 3, H, W) in [-1, 1]; H and W must be multiples of 16."""
        P = self.config.patch_size
        if img.ndim != 4 or img.shape[1] != 3:
            raise ValueError(f"expected images (B, 3, H, W), got shape {tuple(img.shape)}")
        if not img.is_floating_point():
            raise ValueError(f"expected float images in [-1, 1] (prepare_image), got {img.dtype}")
        B, _, H, W = img.shape
        if H % P or W % P:
            raise ValueError(f"image size {H}x{W} is not a multiple of the patch size {P}")
        x = self.patch_embed(img)
        pos = patch_positions(H // P, W // P, B, img.device)
        rope = rope_tables(
            pos[:1],
            self.config.enc_embed_dim // self.config.enc_num_heads,
            self.config.rope_base,
            x.dtype,
        )
        for blk in self.enc_blocks:
            x = blk(x, rope)
        return EncoderOutput(self.enc_norm(x), pos, (H, W))

    def encode_many(self, *imgs: torch.Tensor) -> list[EncoderOutput]:
        """Encode several image batches; same-shaped ones share one encoder pass."""
        if len({tuple(i.shape[1:]) for i in imgs}) == 1 and len(imgs) > 1:
            enc = self.encode(torch.cat(imgs, dim=0))
            outs, start = [], 0
            for i in imgs:
                n = i.shape[0]
                outs.append(enc[start : start + n])
                start += n
            return outs
        return [self.encode(i) for i in imgs]

    # ------------------------------------------------------------------ decoder
    def decode(
        self, enc1: EncoderOutput, enc2: EncoderOutput
    ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Run both decoders; returns each view's head-input list (spec §8).

        Entry 0 is the encoder output, entry l the output of decoder block l, and the last
        entry has ``dec_norm`` applied. Both sides read the previous layer of both sides.
        """
        B = max(enc1.batch, enc2.batch)
        enc1, enc2 = enc1.expand(B), enc2.expand(B)
        cfg = self.config
        hd = cfg.dec_embed_dim // cfg.dec_num_heads
        f1 = self.decoder_embed(enc1.feat)
        f2 = self.decoder_embed(enc2.feat)
        rope1 = rope_tables(enc1.pos[:1], hd, cfg.rope_base, f1.dtype)
        rope2 = rope_tables(enc2.pos[:1], hd, cfg.rope_base, f2.dtype)
        out1, out2 = [enc1.feat], [enc2.feat]
        for blk1, blk2 in zip(self.dec_blocks, self.dec_blocks2, strict=True):
            f1, f2 = blk1(f1, f2, rope1, rope2), blk2(f2, f1, rope2, rope1)
            out1.append(f1)
            out2.append(f2)
        out1[-1] = self.dec_norm(out1[-1])
        out2[-1] = self.dec_norm(out2[-1])
        return out1, out2

    def heads(
        self,
        tokens1: list[torch.Tensor],
        tokens2: list[torch.Tensor],
        hw1: tuple[int, int],
        hw2: tuple[int, int],
    ) -> tuple[HeadOutput, HeadOutput]:
        """Both prediction heads, always in float32 with autocast disabled (spec §9)."""
        dev = tokens1[0].device.type
        with torch.autocast(dev, enabled=False):
            o1 = self.downstream_head1([t.float() for t in tokens1], hw1)
            o2 = self.downstream_head2([t.float() for t in tokens2], hw2)
        return o1, o2

    def decode_pair(
        self, enc1: EncoderOutput, enc2: EncoderOutput
    ) -> tuple[HeadOutput, HeadOutput]:
        """Decode a pair of cached encodings; a batch-1 side is broadcast to the other's batch."""
        t1, t2 = self.decode(enc1, enc2)
        return self.heads(t1, t2, enc1.hw, enc2.hw)

    # ------------------------------------------------------------------ public API
    def forward_pair(self, img1: torch.Tensor, img2: torch.Tensor) -> tuple[HeadOutput, HeadOutput]:
        """Asymmetric inference; ``out2.pts3d`` is view 2's points in view 1's frame."""
        enc1, enc2 = self.encode_many(img1, img2)
        return self.decode_pair(enc1, enc2)

    def forward(self, img1: torch.Tensor, img2: torch.Tensor) -> tuple[HeadOutput, HeadOutput]:
        return self.forward_pair(img1, img2)

    def symmetric_pair(
        self,
        img1: torch.Tensor | EncoderOutput,
        img2: torch.Tensor | EncoderOutput,
    ) -> SymmetricPrediction:
        """Two decoder passes (i, j) and (j, i), stacked [ii, ji, jj, ij] (spec §11)."""
        if isinstance(img1, EncoderOutput) and isinstance(img2, EncoderOutput):
            enc_i, enc_j = img1, img2
        elif isinstance(img1, torch.Tensor) and isinstance(img2, torch.Tensor):
            enc_i, enc_j = self.encode_many(img1, img2)
        else:
            raise TypeError("symmetric_pair takes two images or two EncoderOutputs")
        if enc_i.hw != enc_j.hw:
            raise ValueError(
                f"symmetric stacks need equal image sizes, got {enc_i.hw} and {enc_j.hw}"
            )
        ii, ji = self.decode_pair(enc_i, enc_j)
        jj, ij = self.decode_pair(enc_j, enc_i)
        outs = (ii, ji, jj, ij)
        return SymmetricPrediction(
            X=torch.cat([o.pts3d for o in outs]),
            C=torch.cat([o.conf for o in outs]),
            D=torch.cat([o.desc for o in outs]),
            Q=torch.cat([o.desc_conf for o in outs]),
        )


def resolve_config(
    config: Mast3rConfig | Mapping[str, Any] | None, stored: str | None = None
) -> Mast3rConfig:
    """Config for :func:`load_model`: explicit config, else the official architecture.

    ``stored`` is the constructor string a checkpoint carries; when no config is given it is
    parsed and must describe the official architecture (otherwise pass ``config``).
    """
    if isinstance(config, Mast3rConfig):
        return config
    if config is not None:
        return Mast3rConfig.from_dict(config)
    official = Mast3rConfig.official()
    if stored:
        parsed = Mast3rConfig.from_constructor_string(stored)
        if parsed != official:
            diff = {
                k: (getattr(parsed, k), getattr(official, k))
                for k in Mast3rConfig.model_fields
                if getattr(parsed, k) != getattr(official, k)
            }
            raise CheckpointError(
                "the checkpoint's stored constructor differs from the official ViT-L/512 "
                f"MASt3R (stored vs official: {diff}); pass config= describing it"
            )
    return official


def load_model(
    weights_path: str | Path,
    config: Mast3rConfig | Mapping[str, Any] | None = None,
    device: str | torch.device = "cpu",
) -> Mast3rNet:
    """Build the network and load weights from an official ``.pth`` or a ``.safetensors``.

    Args:
        weights_path: checkpoint file (unpickled with ``weights_only=True`` and an explicit
            allow-list; see :mod:`~sonar_mast3r.models.mast3r.checkpoint`).
        config: a dict in the fixture ``config.json`` schema (``constructor_kwargs`` +
            ``dpt_overrides``), a :class:`Mast3rConfig`, or ``None`` for the official ViT-L.
        device: ``"cpu"``, ``"cuda"``, ``"auto"``...

    Returns:
        The network in eval mode on ``device`` (float32).

    Raises:
        CheckpointError: unreadable or unsafe file, missing/unexpected keys, wrong shapes.
    """
    from sonar_mast3r.models.mast3r.checkpoint import load_into, read_checkpoint
    from sonar_mast3r.runtime import resolve_device

    dev = resolve_device(device)
    ckpt = read_checkpoint(weights_path)
    cfg = resolve_config(config, ckpt.constructor)
    with torch.device("meta"):
        net = Mast3rNet(cfg)
    load_into(net, ckpt.state_dict, source=str(weights_path))
    net.checkpoint_info = ckpt.info()  # type: ignore[assignment]
    return net.to(dev).eval().requires_grad_(False)
