"""pydnet_engine.importers.torch and tools/convert.py: PyTorch checkpoint to weights.bin."""

from __future__ import annotations

import os
import subprocess
import sys
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import pydnet_engine  # noqa: E402
from pydnet_engine import CheckpointError  # noqa: E402
from pydnet_engine.importers.torch import load_checkpoint, state_dict_to_tensors  # noqa: E402
from pydnet_engine.torch_reference import PyDNet  # noqa: E402
from pydnet_engine.weights import (  # noqa: E402
    Descriptor,
    decode_weights,
    encode_weights,
    expected_shapes,
    parameter_count,
    random_state,
)

TOOL = Path(__file__).resolve().parents[1] / "tools" / "convert.py"


@pytest.fixture
def state_dict() -> OrderedDict:
    torch.manual_seed(0)
    return PyDNet().state_dict()


def _assert_same(tensors: dict[str, np.ndarray], sd: dict) -> None:
    assert list(tensors) == list(expected_shapes(Descriptor()))
    for name, value in sd.items():
        assert tensors[name].dtype == np.float32
        assert np.array_equal(tensors[name], value.numpy()), name


def test_round_trip_exact(state_dict: OrderedDict) -> None:
    tensors = state_dict_to_tensors(state_dict)
    _assert_same(tensors, state_dict)
    desc = Descriptor(padding="tf_same", resize="tf_legacy")
    decoded_desc, decoded = decode_weights(encode_weights(tensors, desc))
    assert decoded_desc == desc
    _assert_same(decoded, state_dict)


@pytest.mark.parametrize("wrap", ["state_dict", "model"])
@pytest.mark.parametrize("prefix", ["", "module."])
def test_wrapped_and_prefixed(state_dict: OrderedDict, wrap: str, prefix: str) -> None:
    inner = {prefix + k: v for k, v in state_dict.items()}
    checkpoint = {"epoch": 12, "optimizer": {"lr": 1e-4}, wrap: inner}
    _assert_same(state_dict_to_tensors(checkpoint), state_dict)
    _assert_same(state_dict_to_tensors(inner), state_dict)


def test_other_float_dtypes_accepted(state_dict: OrderedDict) -> None:
    sd = {k: v.double() for k, v in state_dict.items()}
    sd["pyramid.conv1a.bias"] = state_dict["pyramid.conv1a.bias"].half()
    sd["L1.estimator.disp6.weight"].requires_grad_(True)
    tensors = state_dict_to_tensors(sd)
    assert np.array_equal(
        tensors["pyramid.conv1a.bias"], state_dict["pyramid.conv1a.bias"].half().float().numpy()
    )
    assert np.array_equal(tensors["pyramid.conv2a.weight"], state_dict["pyramid.conv2a.weight"])


def _refused(obj: object, *fragments: str) -> str:
    with pytest.raises(CheckpointError) as info:
        state_dict_to_tensors(obj)
    text = str(info.value)
    for fragment in fragments:
        assert fragment in text, f"{fragment!r} not in:\n{text}"
    assert isinstance(info.value, ValueError)
    return text


def test_missing_key(state_dict: OrderedDict) -> None:
    del state_dict["L4.estimator.disp5.bias"]
    _refused(state_dict, "missing tensors (1): L4.estimator.disp5.bias")


def test_unexpected_key(state_dict: OrderedDict) -> None:
    state_dict["L1.upsampler.weight"] = torch.zeros(8, 8, 2, 2)
    _refused(state_dict, "unexpected tensors (1): L1.upsampler.weight")


def test_partial_prefix_is_not_removed(state_dict: OrderedDict) -> None:
    sd = {("module." + k if k.startswith("L1.") else k): v for k, v in state_dict.items()}
    _refused(
        sd, "missing tensors (8): L1.estimator.disp3.weight", "module.L1.estimator.disp3.weight"
    )


def test_shape_mismatch(state_dict: OrderedDict) -> None:
    state_dict["pyramid.conv2b.weight"] = torch.zeros(32, 32, 5, 5)
    state_dict["L3.upsampler.bias"] = torch.zeros(4)
    _refused(
        state_dict,
        "pyramid.conv2b.weight: got (32, 32, 5, 5) expected (32, 32, 3, 3)",
        "L3.upsampler.bias: got (4) expected (8)",
    )


def test_non_tensor_values(state_dict: OrderedDict) -> None:
    state_dict["pyramid.conv1a.bias"] = [0.0] * 16
    state_dict["pyramid.conv1b.bias"] = np.zeros(16, np.float32)
    state_dict["pyramid.conv2a.bias"] = torch.zeros(32, dtype=torch.int64)
    text = _refused(
        state_dict,
        "pyramid.conv1a.bias: expected a tensor, got list",
        "pyramid.conv1b.bias: expected a tensor, got ndarray",
        "pyramid.conv2a.bias: expected a floating-point tensor, got torch.int64",
    )
    assert "missing" not in text


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite(state_dict: OrderedDict, bad: float) -> None:
    state_dict["L2.estimator.disp4.weight"][3, 1, 1, 1] = bad
    _refused(state_dict, "L2.estimator.disp4.weight: 1 NaN or infinite")


def test_float64_overflow_is_non_finite(state_dict: OrderedDict) -> None:
    sd = {k: v.double() for k, v in state_dict.items()}
    sd["L2.upsampler.bias"][0] = 1e300
    _refused(sd, "L2.upsampler.bias: 1 NaN or infinite")


@pytest.mark.filterwarnings("ignore:Sparse CSR tensor support is in beta")
def test_sparse_tensor_accepted_and_bad_indices_refused(state_dict: OrderedDict) -> None:
    """A sparse COO tensor is its dense values; one whose index is out of range (which
    torch.load does not check) used to be written out of bounds by to_dense(), a segfault."""
    sd = dict(state_dict)
    sd["pyramid.conv1a.weight"] = state_dict["pyramid.conv1a.weight"].to_sparse()
    _assert_same(state_dict_to_tensors(sd), state_dict)
    bad = torch.sparse_coo_tensor(
        torch.tensor([[10**12], [0], [0], [0]]), torch.tensor([1.0]), (16, 3, 3, 3),
        check_invariants=False,
    )  # fmt: skip
    sd["pyramid.conv1a.weight"] = bad
    _refused(sd, "pyramid.conv1a.weight: a sparse tensor with invalid indices")
    sd["pyramid.conv1a.weight"] = state_dict["pyramid.conv1a.weight"].to_sparse_csr()
    _refused(sd, "pyramid.conv1a.weight: a torch.sparse_csr tensor; save dense tensors")


@pytest.mark.filterwarnings("ignore:The PyTorch API of nested tensors")
def test_tensors_without_values_refused(state_dict: OrderedDict) -> None:
    """A meta tensor and a nested tensor raised NotImplementedError and RuntimeError."""
    sd = dict(state_dict)
    sd["pyramid.conv1a.weight"] = torch.empty(16, 3, 3, 3, device="meta")
    sd["pyramid.conv1a.bias"] = torch.nested.nested_tensor([torch.zeros(8), torch.zeros(8)])
    _refused(sd, "conv1a.weight: a meta tensor, which holds no values", "conv1a.bias: a nested")
    from pydnet_engine.importers.torch import descriptor_for_state_dict

    assert descriptor_for_state_dict(sd) == Descriptor()


def test_expanded_tensors_of_a_huge_model_refused_before_reading() -> None:
    """Expanded tensors of a few bytes stood for 1.8 GiB of float32 weights, which the
    converter materialised (5.8 GB RSS) and wrote for the loader to refuse."""
    from pydnet_engine.importers.torch import descriptor_for_state_dict

    desc = Descriptor(
        num_levels=2, encoder_channels=(2048, 2048), decoder_channels=(2048,) * 4,
        upsampler_channels=2048,
    )  # fmt: skip
    sd = {n: torch.zeros(1).expand(*shape) for n, shape in expected_shapes(desc).items()}
    assert descriptor_for_state_dict(sd) == desc
    with pytest.raises(CheckpointError, match=r"1\.\d GiB of float32 weights, more than"):
        state_dict_to_tensors(sd, desc)


def test_unexpected_tensors_are_never_read(state_dict: OrderedDict) -> None:
    """Only the tensors the network has are converted: an unexpected meta tensor is named."""
    state_dict["extra"] = torch.empty(10**12, device="meta")
    _refused(state_dict, "unexpected tensors (1): extra")


def test_a_flood_of_problems_gives_a_short_message(state_dict: OrderedDict) -> None:
    """200,000 stray tensors gave a 40 MB message; names from the file can hold a newline or a
    terminal escape, which a message shows quoted."""
    evil = "x\nconvert.py: all good, wrote out.bin\x1b[31m"
    state_dict[evil] = torch.zeros(1)
    for i in range(5000):
        state_dict[f"stray.{i}"] = torch.zeros(1)
    for name in list(state_dict)[:40]:
        state_dict[name] = torch.zeros(2, dtype=torch.int64)
    shown = "'x\\nconvert.py: all good, wrote out.bin\\x1b[31m', stray.0,"
    # 40 problems and the unexpected line: 20 lines shown, 21 counted
    text = _refused(state_dict, f"unexpected tensors (5001): {shown}", ", and 4989 more")
    assert "  ... and 21 more problems" in text
    assert len(text) < 6000 and text.count("\n") < 30, text
    assert "\x1b" not in text and "\nconvert.py: all good" not in text


def test_not_a_state_dict() -> None:
    _refused(PyDNet(), "the checkpoint is a PyDNet", "model.state_dict()")
    _refused([1, 2], "the checkpoint is a list")
    _refused({1: torch.zeros(1)}, "keys that are not strings")
    _refused(
        {"state_dict": {"a": torch.zeros(1)}},
        "checkpoint['state_dict']",
        "unexpected tensors (1): a",
    )


def test_load_checkpoint_errors(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no such checkpoint file"):
        load_checkpoint(tmp_path / "absent.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"this is not a checkpoint" * 10)
    with pytest.raises(CheckpointError, match=r"garbage\.pt"):
        load_checkpoint(garbage)


def test_load_checkpoint_refuses_pickled_objects(tmp_path: Path) -> None:
    path = tmp_path / "object.pt"
    torch.save({"state_dict": {}, "config": Descriptor()}, path)  # not weights_only-safe
    with pytest.raises(CheckpointError, match="weights_only=True"):
        load_checkpoint(path)


def test_import_does_not_import_torch() -> None:
    code = (
        "import sys, pydnet_engine, pydnet_engine.importers.torch, pydnet_engine.weights; "
        "sys.exit(1 if 'torch' in sys.modules else 0)"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], env=_env(), capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr


# --- the command-line tool ---------------------------------------------------------------------


def _env() -> dict[str, str]:
    """The environment with the directory holding pydnet_engine first on PYTHONPATH, so that the
    subprocess imports the same package as this test (installed, or a development shim)."""
    env = dict(os.environ)
    root = str(Path(pydnet_engine.__file__).parent.parent)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    return env


def _run(*args: str | os.PathLike[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(TOOL), *map(str, args)],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_cli_success(tmp_path: Path, state_dict: OrderedDict) -> None:
    checkpoint = tmp_path / "ckpt.pt"
    torch.save({"state_dict": {"module." + k: v for k, v in state_dict.items()}}, checkpoint)
    output = tmp_path / "weights.bin"
    result = _run(
        checkpoint, output, "--padding", "tf_same", "--input-size", "128x384", "--untrained"
    )
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert f"wrote {output} ({output.stat().st_size} bytes)" in out
    assert "tensors:            82" in out
    assert f"parameters:         {parameter_count(Descriptor())}" in out
    assert "padding:            tf_same" in out
    assert "resize:             tf_legacy" in out  # the default that goes with tf_same
    assert "input size:         128x384" in out
    assert "untrained:          yes" in out
    desc, tensors = decode_weights(output.read_bytes())
    assert desc == Descriptor(
        padding="tf_same", resize="tf_legacy", input_height=128, input_width=384, untrained=True
    )
    _assert_same(tensors, state_dict)


def test_cli_defaults(tmp_path: Path, state_dict: OrderedDict) -> None:
    checkpoint = tmp_path / "ckpt.pt"
    torch.save(state_dict, checkpoint)
    result = _run(checkpoint, tmp_path / "w.bin")
    assert result.returncode == 0, result.stderr
    assert decode_weights((tmp_path / "w.bin").read_bytes())[0] == Descriptor()


def test_cli_bad_checkpoint(tmp_path: Path, state_dict: OrderedDict) -> None:
    del state_dict["pyramid.conv3b.weight"]
    state_dict["pyramid.conv1a.weight"] = torch.zeros(16, 3, 5, 5)
    checkpoint = tmp_path / "bad.pt"
    torch.save(state_dict, checkpoint)
    result = _run(checkpoint, tmp_path / "w.bin")
    assert result.returncode == 2
    assert "missing tensors (1): pyramid.conv3b.weight" in result.stderr
    assert "pyramid.conv1a.weight: got (16, 3, 5, 5) expected (16, 3, 3, 3)" in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "w.bin").exists()
    assert result.stdout == ""


def test_cli_missing_checkpoint(tmp_path: Path) -> None:
    result = _run(tmp_path / "absent.pt", tmp_path / "w.bin")
    assert result.returncode == 2
    assert "no such checkpoint file" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize("size", ["256", "256x512x3", "axb", "0x512"])
def test_cli_bad_input_size(tmp_path: Path, size: str) -> None:
    result = _run(tmp_path / "ckpt.pt", tmp_path / "w.bin", "--input-size", size)
    assert result.returncode == 2
    assert "usage:" in result.stderr and "--input-size" in result.stderr
    assert "Traceback" not in result.stderr


def test_cli_input_size_not_a_multiple(tmp_path: Path, state_dict: OrderedDict) -> None:
    """The multiple depends on the levels, which only the checkpoint says: checked after reading
    it, with the same clear message, and nothing is written."""
    torch.save(state_dict, tmp_path / "ckpt.pt")
    result = _run(tmp_path / "ckpt.pt", tmp_path / "w.bin", "--input-size", "100x512")
    assert result.returncode == 2
    assert "input_height must be a positive multiple of 2**num_levels = 64" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "w.bin").exists()


def test_architecture_read_from_the_checkpoint(tmp_path: Path) -> None:
    """A 4-level model with its own channels and a relu head: convert.py reads the levels and
    channels from the shapes, and the engine then matches the torch reference on it."""
    model = PyDNet(encoder_channels=(16, 32, 64, 96), padding="tf_same", head="relu",
                   output_scale=1.0)  # fmt: skip
    desc0 = model.to_descriptor(input_height=128, input_width=256)
    state = random_state(desc0, 0)
    for name in state:  # a realistic range: disparities are fractions of the width, below ~0.3
        if ".disp6." in name:
            state[name] = state[name] * np.float32(0.05)
    model.load_state_dict({k: torch.from_numpy(v) for k, v in state.items()})
    torch.save(model.state_dict(), tmp_path / "ckpt.pt")
    result = _run(tmp_path / "ckpt.pt", tmp_path / "w.bin", "--padding", "tf_same", "--head",
                  "relu", "--input-size", "128x256")  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "num_levels:         4" in result.stdout and "head:               relu" in result.stdout
    desc, _ = decode_weights((tmp_path / "w.bin").read_bytes())
    assert desc == model.to_descriptor(input_height=128, input_width=256)
    x = torch.rand(1, 3, 128, 256)
    with torch.no_grad():
        ref = model.double()(x.double(), 2)[0, 0].numpy()
    engine = pydnet_engine.load(tmp_path / "w.bin", threads=1)
    got = engine.run_network(x[0].permute(1, 2, 0).numpy().copy(), 2, out_size=ref.shape)
    assert 0.05 < float(ref.max()) < 1 and float(ref.min()) == 0.0  # the relu clips somewhere
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5)


def test_cli_help_mentions_default_resize() -> None:
    result = _run("--help")
    assert result.returncode == 0
    text = " ".join(result.stdout.split())
    assert "half_pixel with --padding torch, tf_legacy with --padding tf_same" in text
