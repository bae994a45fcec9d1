"""Export round trip, metadata, names, alignment and the folded mask scale."""
import json
import struct

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from scv.config import ScvConfig, preset
from scv.export import check_alignment, expected_shapes, export_model, load_model, read_header
from scv.model import ScvStereo


@pytest.mark.parametrize("name", ["fast", "accurate"])
def test_round_trip_metadata_alignment(tmp_path, name):
    torch.manual_seed(0)
    cfg = preset(name)
    m = ScvStereo(cfg).eval()
    p = export_model(m, tmp_path / f"{name}.safetensors", name, trained_steps=123, trained_hours=0.5,
                     input_scale=1.25)
    n, hdr = read_header(p)
    assert n % 8 == 0
    meta = hdr["__metadata__"]
    assert meta["format"] == "scv-stereo" and meta["format_version"] == "1"
    assert meta["name"] == name and meta["trained_steps"] == "123"
    assert float(meta["trained_hours"]) == 0.5
    assert meta["input_scale"] == "1.25"
    with pytest.raises(ValueError, match="1.3"):
        export_model(m, tmp_path / "bad.safetensors", name, input_scale=1.3)
    assert json.loads(meta["config"]) == cfg.to_dict()
    shapes = expected_shapes(cfg)
    tensors = {k: v for k, v in hdr.items() if k != "__metadata__"}
    assert set(tensors) == set(shapes)
    for k, info in tensors.items():
        assert info["dtype"] == "F32"
        assert tuple(info["shape"]) == shapes[k]
        assert (8 + n + info["data_offsets"][0]) % 4 == 0
    check_alignment(p)
    with safe_open(str(p), framework="pt") as f:
        w2 = f.get_tensor("up.conv2.weight")
        b2 = f.get_tensor("up.conv2.bias")
        stem = f.get_tensor("enc.stem.weight")
    assert torch.equal(w2, m.up.conv2.weight.detach() * 0.25)
    assert torch.equal(b2, m.up.conv2.bias.detach() * 0.25)
    assert torch.equal(stem, m.enc.stem.weight.detach())
    m2, meta2 = load_model(p)
    assert meta2["name"] == name
    l = torch.randint(0, 256, (1, 24, 40, 3), dtype=torch.uint8)
    r = torch.randint(0, 256, (1, 24, 40, 3), dtype=torch.uint8)
    with torch.no_grad():
        a = m(l, r, iters=3)["disp_full"][-1]
        b = m2(l, r, iters=3)["disp_full"][-1]
    assert torch.allclose(a, b, atol=1e-5)


def test_fast_contract_names():
    shapes = expected_shapes(preset("fast"))
    assert shapes["upd.corr.weight"] == (32, 45, 1, 1)
    assert shapes["upd.motion.weight"] == (31, 33, 3, 3)
    assert shapes["upd.gru.z.weight"] == (32, 96, 1, 1)
    assert shapes["ctx.conv.weight"] == (64, 32, 1, 1)
    assert shapes["up.conv2.weight"] == (144, 32, 1, 1)
    assert "enc.res0.conv1.weight" in shapes and "enc.res1.conv1.weight" not in shapes
    assert shapes["cost.log_scale"] == (1,)
    assert len(shapes) == 1 + 2 * 15


def test_loader_rejects_bad_files(tmp_path):
    torch.manual_seed(0)
    m = ScvStereo(preset("fast"))
    p = export_model(m, tmp_path / "m.safetensors", "fast")
    with safe_open(str(p), framework="pt") as f:
        t = {k: f.get_tensor(k) for k in f.keys()}
        meta = dict(f.metadata())
    bad = tmp_path / "v2.safetensors"
    save_file(t, str(bad), metadata={**meta, "format_version": "2"})
    with pytest.raises(ValueError, match="format_version"):
        load_model(bad)
    t2 = dict(t)
    t2["extra.weight"] = torch.zeros(1)
    bad2 = tmp_path / "extra.safetensors"
    save_file(t2, str(bad2), metadata=meta)
    with pytest.raises(ValueError, match="extra"):
        load_model(bad2)


def test_check_alignment_detects_misalignment(tmp_path):
    # hand-build a file whose only tensor starts at an odd offset
    hdr = json.dumps({"x": {"dtype": "F32", "shape": [1], "data_offsets": [1, 5]}}).encode()
    hdr += b" " * ((-len(hdr)) % 8)
    p = tmp_path / "bad.safetensors"
    p.write_bytes(struct.pack("<Q", len(hdr)) + hdr + b"\0" * 5)
    with pytest.raises(ValueError, match="aligned"):
        check_alignment(p)


def test_canonical_writer_is_byte_stable_and_readable(tmp_path):
    from scv.st_io import save_safetensors
    t = {"b": torch.arange(6, dtype=torch.float32).view(2, 3), "a": torch.ones(3, dtype=torch.float64)}
    meta = {"z": "1", "format": "x", "name": "n"}
    save_safetensors(tmp_path / "1.safetensors", t, meta)
    save_safetensors(tmp_path / "2.safetensors", dict(reversed(list(t.items()))), dict(reversed(list(meta.items()))))
    assert (tmp_path / "1.safetensors").read_bytes() == (tmp_path / "2.safetensors").read_bytes()
    check_alignment(tmp_path / "1.safetensors")
    with safe_open(str(tmp_path / "1.safetensors"), framework="pt") as f:
        assert f.metadata() == meta
        assert torch.equal(f.get_tensor("b"), t["b"])
        assert f.get_tensor("a").dtype == torch.float32
