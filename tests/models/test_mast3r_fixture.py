"""Our MASt3R against the reference's tiny-model fixture (shared/fixtures/mast3r_tiny).

Criterion: max|ours − ref| / max|ref| <= 2e-5 per tensor (a correct float32 implementation
lands near 2e-6; a wrong LayerNorm eps gives ~1e-4, see the fixture README).
"""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file

from sonar_mast3r.models.mast3r import EncoderOutput
from sonar_mast3r.models.mast3r.rope import apply_rope, rope_tables
from tests.models.mast3r_helpers import TOL, rel_err

KEYS = ("pts3d", "conf", "desc", "desc_conf")

pytestmark = pytest.mark.usefixtures("one_thread")


def _asym_errors(model, inp, ref) -> dict[str, float]:
    with torch.inference_mode():
        o1, o2 = model.forward_pair(inp["view1.img"], inp["view2.img"])
    errs = {}
    for k in KEYS:
        errs[f"view1.{k}"] = rel_err(getattr(o1, k), ref[f"asym.view1.{k}"])
        k2 = "pts3d_in_other_view" if k == "pts3d" else k
        errs[f"view2.{k2}"] = rel_err(getattr(o2, k), ref[f"asym.view2.{k2}"])
    return errs


@pytest.mark.parametrize("pair", ["A", "B"])
def test_asymmetric_outputs_match_reference(tiny, pair):
    root, model = tiny
    inp = load_file(root / f"inputs_pair{pair}.safetensors")
    ref = load_file(root / f"ref_pair{pair}.safetensors")
    errs = _asym_errors(model, inp, ref)
    assert len(errs) == 8
    bad = {k: v for k, v in errs.items() if not v <= TOL}
    assert not bad, f"pair {pair}: {bad}"


def test_symmetric_stacks_match_reference(tiny):
    root, model = tiny
    inp = load_file(root / "inputs_pairA.safetensors")
    ref = load_file(root / "ref_pairA.safetensors")
    with torch.inference_mode():
        # MASt3R-SLAM style: each view encoded alone, then two decoder passes.
        enc_i, enc_j = model.encode(inp["view1.img"]), model.encode(inp["view2.img"])
        sym = model.symmetric_pair(enc_i, enc_j)
        sym_img = model.symmetric_pair(inp["view1.img"], inp["view2.img"])
    for k in "XCDQ":
        assert rel_err(getattr(sym, k), ref[f"slam_sym.{k}"]) <= TOL, k
        assert rel_err(getattr(sym_img, k), ref[f"slam_sym.{k}"]) <= TOL, k


def test_cached_encoding_reused_for_many_frames(tiny):
    """Tracking pattern: one keyframe encoding decoded against a batch of frames."""
    root, model = tiny
    inp = load_file(root / "inputs_pairA.safetensors")
    ref = load_file(root / "ref_pairA.safetensors")
    with torch.inference_mode():
        key = model.encode(inp["view2.img"])
        frames = model.encode(torch.cat([inp["view1.img"], inp["view1.img"].flip(-1)]))
        o1, o2 = model.decode_pair(frames, key)  # key (batch 1) broadcasts to batch 2
    assert o1.pts3d.shape == (2, 48, 64, 3)
    assert rel_err(o1.pts3d[:1], ref["asym.view1.pts3d"]) <= TOL
    assert rel_err(o2.desc[:1], ref["asym.view2.desc"]) <= TOL
    assert not torch.allclose(o1.pts3d[0], o1.pts3d[1])


def test_intermediates_match_debug_dump(tiny):
    """Localises a mismatch: encoder, decoder and head stages of the pair-A forward."""
    root, model = tiny
    inp = load_file(root / "inputs_pairA.safetensors")
    dbg = load_file(root / "debug_pairA_asym.safetensors")
    got: dict[str, torch.Tensor] = {}
    calls: dict[str, int] = {}

    def hook(name):
        def fn(_m, _i, out):
            n = calls.get(name, 0)
            calls[name] = n + 1
            got[f"{name}#{n}"] = out.detach().clone()

        return fn

    mods = {
        "patch_embed": model.patch_embed,
        "enc_norm": model.enc_norm,
        "decoder_embed": model.decoder_embed,
        "dec_norm": model.dec_norm,
    }
    for k, blk in enumerate(model.enc_blocks):
        mods[f"enc{k}"] = blk
    for k in range(model.config.dec_depth):
        mods[f"dec1_{k}"] = model.dec_blocks[k]
        mods[f"dec2_{k}"] = model.dec_blocks2[k]
    for h, head in ((1, model.downstream_head1), (2, model.downstream_head2)):
        for k in range(4):
            mods[f"h{h}.act{k}"] = head.dpt.act_postprocess[k]
            mods[f"h{h}.rn{k}"] = head.dpt.scratch.layer_rn[k]
        for k in range(1, 5):
            mods[f"h{h}.refine{k}"] = getattr(head.dpt.scratch, f"refinenet{k}")
        mods[f"h{h}.dpt"] = head.dpt
        mods[f"h{h}.mlp"] = head.head_local_features
    handles = [m.register_forward_hook(hook(n)) for n, m in mods.items()]
    try:
        with torch.inference_mode():
            model.forward_pair(inp["view1.img"], inp["view2.img"])
    finally:
        for hd in handles:
            hd.remove()

    pairs = []
    for v in (1, 2):
        b = v - 1  # both views share one batched encoder pass: view1 = [0], view2 = [1]
        pairs.append((f"patch_embed.tokens.view{v}", got["patch_embed#0"][b : b + 1]))
        for k in range(len(model.enc_blocks)):
            pairs.append((f"enc.block{k}.view{v}", got[f"enc{k}#0"][b : b + 1]))
        pairs.append((f"enc.out.view{v}", got["enc_norm#0"][b : b + 1]))
        pairs.append((f"dec.embed.view{v}", got[f"decoder_embed#{b}"]))
        for k in range(model.config.dec_depth):
            pairs.append((f"dec.block{k}.view{v}", got[f"dec{v}_{k}#0"]))
        pairs.append((f"dec.out_normed.view{v}", got[f"dec_norm#{b}"]))
        for k in range(4):
            pairs.append((f"head{v}.act_postprocess{k}", got[f"h{v}.act{k}#0"]))
            pairs.append((f"head{v}.layer_rn{k}", got[f"h{v}.rn{k}#0"]))
        for k in range(1, 5):
            pairs.append((f"head{v}.refinenet{k}", got[f"h{v}.refine{k}#0"]))
        pairs.append((f"head{v}.dpt_out", got[f"h{v}.dpt#0"]))
        pairs.append((f"head{v}.local_mlp_out", got[f"h{v}.mlp#0"]))
    bad = {name: rel_err(ours, dbg[name]) for name, ours in pairs}
    bad = {k: v for k, v in bad.items() if not v <= TOL}
    assert not bad, bad
    enc = model.encode(inp["view1.img"])
    assert isinstance(enc, EncoderOutput)
    assert torch.equal(enc.pos, dbg["patch_embed.pos.view1"])


@pytest.mark.parametrize("hd", [12, 8])
def test_rope_matches_reference(tiny, hd):
    root, _ = tiny
    dbg = load_file(root / "debug_pairA_asym.safetensors")
    t, pos = dbg[f"rope.hd{hd}.tokens_in"], dbg[f"rope.hd{hd}.pos"]
    out = apply_rope(t, *rope_tables(pos, hd, 100.0))
    assert rel_err(out, dbg[f"rope.hd{hd}.tokens_out"]) <= 1e-6
