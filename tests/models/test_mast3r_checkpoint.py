"""Checkpoint safety, strict key checking, conversion and the full-size key manifest."""

from __future__ import annotations

import argparse
import json
import os
import pickle
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from sonar_mast3r.errors import CheckpointError, ConfigError
from sonar_mast3r.models.mast3r import (
    Mast3rConfig,
    Mast3rNet,
    convert_checkpoint,
    load_model,
    read_checkpoint,
)
from sonar_mast3r.models.mast3r.checkpoint import alias_groups, check_state_dict

pytestmark = pytest.mark.usefixtures("one_thread")


class _Evil:
    """Unpickling this would run a shell command that creates a marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture(scope="module")
def tiny_root(shared_dir: Path) -> Path:
    root = shared_dir / "fixtures" / "mast3r_tiny"
    if not root.is_dir():
        pytest.skip("mast3r_tiny fixture not available")
    return root


@pytest.fixture(scope="module")
def tiny_cfg(tiny_root: Path) -> dict:
    return json.loads((tiny_root / "config.json").read_text())


@pytest.fixture(scope="module")
def tiny_sd(tiny_root: Path) -> dict[str, torch.Tensor]:
    return load_file(tiny_root / "model.safetensors")


def test_full_size_model_matches_manifest(shared_dir: Path):
    manifest = shared_dir / "fixtures" / "mast3r_vitl512_state_dict_manifest.txt"
    if not manifest.is_file():
        pytest.skip("manifest not available")
    rows = []
    for line in manifest.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        name, shape, dtype = line.split("\t")
        rows.append((name, tuple(json.loads(shape)), dtype))
    assert len(rows) == 1017
    with torch.device("meta"):
        net = Mast3rNet(None)  # official ViT-L, no memory allocated
    sd = net.state_dict()
    ours = [(k, tuple(v.shape), str(v.dtype).removeprefix("torch.")) for k, v in sd.items()]
    missing = {r[0] for r in rows} - set(sd)
    unexpected = set(sd) - {r[0] for r in rows}
    assert not missing and not unexpected, (sorted(missing)[:5], sorted(unexpected)[:5])
    assert ours == rows  # same names, shapes, dtypes and order
    assert sum(p.numel() for p in net.parameters()) == 688_638_856
    groups = alias_groups(net)
    assert len(groups) == 8 and all(len(g) == 2 for g in groups)


def test_official_constructor_string_parses_to_official(tiny_cfg):
    s = tiny_cfg["official_constructor_string"]
    assert Mast3rConfig.from_constructor_string(s) == Mast3rConfig.official()
    assert Mast3rConfig.official().hooks == (0, 6, 9, 12)
    assert Mast3rConfig.from_dict(tiny_cfg).hooks == (0, 5, 7, 10)


@pytest.mark.parametrize(
    "bad",
    [
        "__import__('os').system('echo hi')",
        "AsymmetricMASt3R(enc_depth=__import__('os').getpid())",
        "AsymmetricCroCo3DStereo(head_type='dpt')",
        "AsymmetricMASt3R(head_type='linear')",
        "AsymmetricMASt3R(no_such_arg=1)",
    ],
)
def test_constructor_string_is_never_evaluated(bad):
    with pytest.raises(ConfigError):
        Mast3rConfig.from_constructor_string(bad)


def test_bad_config_dict_is_a_config_error(tiny_cfg):
    cfg = json.loads(json.dumps(tiny_cfg))
    cfg["constructor_kwargs"]["enc_num_heads"] = 5  # 24 not divisible by 5
    with pytest.raises(ConfigError, match="divisible"):
        Mast3rConfig.from_dict(cfg)
    with pytest.raises(ConfigError, match="dpt_overrides"):
        Mast3rConfig.from_dict({"constructor_kwargs": {}, "dpt_overrides": {"width": 3}})


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
@pytest.mark.parametrize("legacy", [None, 2, 4])
def test_malicious_pickle_is_refused_and_not_executed(tmp_path, tiny_sd, legacy):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pth"
    payload = {"model": tiny_sd, "args": _Evil(marker)}
    if legacy is not None:  # a raw pickle instead of torch's zip container
        with path.open("wb") as fh:
            pickle.dump(payload, fh, protocol=legacy)
    else:
        torch.save(payload, path)
    with pytest.raises(CheckpointError, match="refusing to unpickle"):
        read_checkpoint(path)
    with pytest.raises(CheckpointError):
        load_model(path, config=None)
    assert not marker.exists()


def test_pth_with_training_args_loads(tmp_path, tiny_sd, tiny_cfg, tiny_root):
    path = tmp_path / "tiny.pth"
    args = argparse.Namespace(model="AsymmetricMASt3R(enc_depth=3)", lr=1e-4, epochs=10)
    torch.save({"model": tiny_sd, "args": args, "epoch": 9}, path)
    ckpt = read_checkpoint(path)
    assert ckpt.format == "pth" and ckpt.constructor == args.model
    assert ckpt.extra["epoch"] == 9
    net = load_model(path, config=tiny_cfg)
    ref = load_model(tiny_root / "model.safetensors", config=tiny_cfg)
    for (k, a), (_, b) in zip(net.state_dict().items(), ref.state_dict().items(), strict=True):
        assert torch.equal(a, b), k
    # Without a config the stored constructor must describe the official model.
    with pytest.raises(CheckpointError, match="differs from the official"):
        load_model(path, config=None)


def test_convert_round_trip(tmp_path, tiny_sd, tiny_cfg):
    src = tmp_path / "tiny.pth"
    args = argparse.Namespace(model="AsymmetricMASt3R(enc_depth=3)")
    torch.save({"model": tiny_sd, "args": args}, src)
    dst = tmp_path / "out" / "tiny.safetensors"
    convert_checkpoint(src, dst, config=tiny_cfg)
    back = read_checkpoint(dst)
    assert back.format == "safetensors" and back.constructor == args.model
    assert set(back.state_dict) == set(tiny_sd)
    assert all(torch.equal(back.state_dict[k], v) for k, v in tiny_sd.items())
    assert not list(dst.parent.glob(".*.tmp"))


def test_strict_check_names_missing_unexpected_and_shapes(tiny_sd, tiny_cfg):
    with torch.device("meta"):
        net = Mast3rNet(Mast3rConfig.from_dict(tiny_cfg))
    sd = dict(tiny_sd)
    sd.pop("enc_norm.weight")
    sd["extra.weight"] = torch.zeros(1)
    sd["decoder_embed.bias"] = torch.zeros(3)
    with pytest.raises(CheckpointError) as exc:
        check_state_dict(net, sd)
    msg = str(exc.value)
    assert "enc_norm.weight" in msg and "extra.weight" in msg and "decoder_embed.bias" in msg


def test_weights_that_cannot_run_are_refused(tiny_sd, tiny_cfg):
    """Sparse, data-less, 8-bit float or non-finite weights: a CheckpointError at load."""
    with torch.device("meta"):
        net = Mast3rNet(Mast3rConfig.from_dict(tiny_cfg))
    assert check_state_dict(net, tiny_sd)
    key = "enc_norm.weight"
    w = tiny_sd[key]
    for bad, match in [
        (w.to_sparse(), "sparse or meta"),
        (torch.empty(w.shape, device="meta"), "sparse or meta"),
        (w.to(torch.float8_e4m3fn), "another dtype"),
        (torch.full_like(w, float("nan")), "NaN or infinite"),
    ]:
        with pytest.raises(CheckpointError, match=match):
            check_state_dict(net, {**tiny_sd, key: bad})


def test_aliases_accepted_under_either_name_but_must_agree(tiny_sd, tiny_cfg):
    with torch.device("meta"):
        net = Mast3rNet(Mast3rConfig.from_dict(tiny_cfg))
    key_a = "downstream_head1.dpt.scratch.layer_rn.2.weight"
    key_b = "downstream_head1.dpt.scratch.layer3_rn.weight"
    one = {k: v for k, v in tiny_sd.items() if k != key_b}
    full = check_state_dict(net, one)
    assert torch.equal(full[key_b], tiny_sd[key_a])
    bad = dict(tiny_sd)
    bad[key_b] = bad[key_a] + 1
    with pytest.raises(CheckpointError, match="differ"):
        check_state_dict(net, bad)


def test_unreadable_files_are_checkpoint_errors(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        read_checkpoint(tmp_path / "nope.pth")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"this is not a checkpoint at all")
    with pytest.raises(CheckpointError):
        read_checkpoint(junk)


def test_flat_config_dict_and_official_defaults():
    cfg = Mast3rConfig.from_dict({"enc_embed_dim": 48, "enc_num_heads": 4, "dec_depth": 8})
    assert cfg.enc_embed_dim == 48 and cfg.hooks == (0, 4, 6, 8)
    assert cfg.dpt_layer_dims == (96, 192, 384, 768) and cfg.desc_dim == 24
    with pytest.raises(ConfigError):
        Mast3rConfig.from_dict({"enc_embed_dim": 48, "bogus": 1})
