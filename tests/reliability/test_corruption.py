"""Corruption caught: malformed or flipped attributes and bytes in the frames and features caches, flipped bits in
checkpoints and Q-network files, weights that are not finite.

Real caches (the tiny world, preprocessed and pretrained once per test run), real CLI calls, and `schedcp`
as a real subprocess where a test kills, limits or races it."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from _helpers import one_line_error
from robust import DS, artifacts, cli, features_file, ok


def flip_bytes(path: Path, offset: int, n: int = 16) -> None:
    with open(path, "r+b") as f:
        f.seek(offset + 8)
        old = f.read(n)
        f.seek(offset + 8)
        f.write(bytes((b ^ 0x5A) for b in old))


FRAME_COMMANDS = [
    ["train", "--episodes", "10", "--dataset", DS],
    ["eval", "--bandwidth", "300kHz", "--dataset", DS],
    ["pretrain", "--preset", "tiny", "--resume"],
    ["case-study", "--frame", "0", "--dataset", DS],
    ["case-study", "--dataset", DS],
    ["observations", "--dataset", DS],
]


def _set_attr(path: Path, name: str, value) -> None:
    with h5py.File(path, "a") as f:
        if value is None:
            del f.attrs[name]
        else:
            f.attrs[name] = value


def flip_one_bit_in_a_tensor(path: Path) -> str:
    """Flip one bit in the middle of the largest member of a torch archive (a tensor's bytes); returns its name."""
    import struct
    import zipfile

    with zipfile.ZipFile(path) as zf:
        info = max(zf.infolist(), key=lambda i: i.file_size)
    data = bytearray(path.read_bytes())
    off = info.header_offset
    name_len, extra_len = struct.unpack("<HH", data[off + 26:off + 30])
    data[off + 30 + name_len + extra_len + info.file_size // 2] ^= 0x10
    path.write_bytes(bytes(data))
    return info.filename


@pytest.mark.parametrize("attr, value", [("agent_names", None), ("agent_names", "["), ("bev_range_m", "wide"),
                                         ("schema_version", "one"), ("config", None), ("z_range_m", "[1]"),
                                         ("bev_range_m", 64.0), ("agent_names", '["id_1", "id_0", "id_2"]')])
def test_frames_h5_with_a_missing_or_malformed_attribute(cache, attr, value):
    frames = cache / DS / "frames.h5"
    _set_attr(frames, attr, value)
    for args in FRAME_COMMANDS:
        one_line_error(cli(cache, *args), "frames.h5")
    r = ok(cli(cache, "info"))  # info lists the problem instead of failing
    assert "frames.h5" in r.output and ("attribute" in r.output or "schema" in r.output)
    if attr == "agent_names":
        ok(cli(cache, "report", "--dataset", DS))  # the report reads the results only
    ok(cli(cache, "preprocess", "--preset", "tiny"))  # preprocess rebuilds it (the input did not change)
    ok(cli(cache, "train", "--episodes", "10", "--name", "after", "--dataset", DS))


@pytest.mark.parametrize("dataset, commands", [
    ("agents/pose", (["train", "--episodes", "10", "--dataset", DS], ["eval", "--bandwidth", "300kHz", "--dataset", DS],
                     ["case-study", "--frame", "0", "--dataset", DS])),
    ("points/data", (["pretrain", "--preset", "tiny", "--seed", "9"],)),
])
def test_corruption_inside_frames_h5_is_detected(cache, dataset, commands):
    """frames.h5 carries fletcher32 checksums: a flipped chunk is a one-line error, not wrong numbers, and the
    cache is left as it was."""
    frames = cache / DS / "frames.h5"
    with h5py.File(frames, "r") as f:
        offsets = [f[dataset].id.get_chunk_info(i).byte_offset for i in range(f[dataset].id.get_num_chunks())]
    for off in offsets:
        flip_bytes(frames, int(off))
    before = artifacts(cache)
    for args in commands:
        one_line_error(cli(cache, *args), "frames.h5", "corrupt")
    assert artifacts(cache) == before


@pytest.mark.parametrize("artifact, commands", [
    ("agents/a/seed_0/checkpoint.pt", (["eval", "--bandwidth", "300kHz", "--methods", "a", "--dataset", DS],
                                       ["case-study", "--methods", "a", "--dataset", DS])),
    ("agents/a/seed_0/resume.pt", (["train", "--episodes", "200", "--name", "a", "--resume", "--dataset", DS],)),
    ("detector/detector.pt", (["eval", "--bandwidth", "300kHz", "--methods", "round_robin", "--dataset", DS],
                              ["case-study", "--methods", "round_robin", "--dataset", DS])),
])
def test_one_flipped_bit_in_a_checkpoint_is_refused(cache, artifact, commands):
    """torch checks no CRC: a changed bit in a .pt loaded as other weights, silently. Every reader checks the
    archive's CRC-32s first: a one-line error naming the file, and nothing written."""
    path = cache / DS / artifact
    member = flip_one_bit_in_a_tensor(path)
    before = artifacts(cache)
    for args in commands:
        r = cli(cache, *args)
        if artifact.startswith("detector") and args[0] == "eval":  # eval already checks the features' detector hash
            one_line_error(r, path.name, "rebuild the features")
        else:
            one_line_error(r, path.name, "CRC-32", member.rsplit("/", 1)[-1])
    assert artifacts(cache) == before


@pytest.mark.parametrize("attr, value", [("num_collaborators", 1), ("detector_config", '{"fusion": "max"}')])
def test_a_changed_attribute_of_the_features_cache_is_refused(cache, attr, value):
    """A valid-looking value (the frames' bev_range_m 32 -> 64 read as current before): the attributes' SHA-256,
    written with them, no longer matches; every reader refuses in one line, nothing written."""
    _set_attr(features_file(cache), attr, value)
    before = artifacts(cache)
    for args in (["train", "--episodes", "10", "--dataset", DS], ["eval", "--bandwidth", "300kHz", "--dataset", DS]):
        one_line_error(cli(cache, *args), features_file(cache).name, "attributes were changed")
    assert artifacts(cache) == before


@pytest.mark.parametrize("dataset", ["tables/tau_e", "features/tau0", "selection/order", "gt/boxes"])
def test_random_bytes_inside_features_h5(cache, dataset):
    f = features_file(cache)
    with h5py.File(f, "r") as h5:
        offsets = [h5[dataset].id.get_chunk_info(i).byte_offset for i in range(h5[dataset].id.get_num_chunks())]
    for off in offsets:  # every row's chunk
        flip_bytes(f, int(off))
    commands = [["train", "--episodes", "10", "--dataset", DS], ["eval", "--bandwidth", "300kHz", "--dataset", DS]]
    if dataset == "tables/tau_e":
        commands += [["case-study", "--frame", "0", "--dataset", DS], ["observations", "--dataset", DS]]
    for args in commands:
        r = cli(cache, *args)
        if dataset == "gt/boxes" and args[0] == "train":
            ok(r)  # training does not read the ground truth
        else:
            one_line_error(r, f.name, "corrupt")


def test_random_bytes_anywhere_in_features_h5_never_give_a_traceback(cache):
    f = features_file(cache)
    data = bytearray(f.read_bytes())
    rng = np.random.default_rng(0)
    for off in rng.integers(512, len(data) - 64, size=24):
        data[off:off + 32] = rng.integers(0, 256, 32, dtype=np.uint8).tobytes()
    f.write_bytes(bytes(data))
    for args in (["train", "--episodes", "10", "--dataset", DS], ["eval", "--bandwidth", "300kHz", "--dataset", DS]):
        r = cli(cache, *args)
        if r.exit_code != 0:
            one_line_error(r, f.name)


def test_an_agent_with_weights_that_are_not_finite_is_refused(cache):
    ckpt = cache / DS / "agents" / "a" / "seed_0" / "checkpoint.pt"
    payload = torch.load(ckpt, weights_only=True)
    best = payload.get("best_online") or payload["state"]["best_online"]
    first = next(iter(best))
    best[first] = torch.full_like(best[first], float("nan"))
    torch.save(payload, ckpt)
    one_line_error(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a", "--dataset", DS),
                   str(ckpt), "not finite")


def test_one_flipped_bit_in_a_q_network_file_is_refused(tmp_path):
    import torch

    from schedcp_cli.errors import SchedcpError
    from schedcp_cli.rl.plugins import load_q_network, save_q_network
    from schedcp_cli.scheduling.env import state_dim

    g = torch.Generator().manual_seed(0)
    layers = [(torch.randn(8, state_dim(3, False, False), generator=g), torch.zeros(8)),
              (torch.randn(3, 8, generator=g), torch.zeros(3))]
    path = save_q_network(tmp_path / "m.qnet.pt", layers, collaborators=3)
    load_q_network(path)  # whole: loads
    flip_one_bit_in_a_tensor(path)
    with pytest.raises(SchedcpError, match="CRC-32"):
        load_q_network(path)
