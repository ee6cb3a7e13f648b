"""The developer tools (tools/*.py) on bad arguments and files: one clear error line and a
non-zero exit, never a traceback; tools/check.py's --tolerance taken as given."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pydnet_engine.weights import Descriptor

ROOT = Path(__file__).resolve().parents[1]
MISSING = "/nonexistent/weights.bin"


def run_tool(name: str, *args: str, code: str | None = None) -> subprocess.CompletedProcess:
    """tools/NAME.py with args, in a subprocess (or ``code`` given to python -c, which runs it)."""
    command = [sys.executable, str(ROOT / "tools" / f"{name}.py"), *args]
    if code is not None:
        command = [sys.executable, "-c", code, *command[1:]]
    return subprocess.run(command, capture_output=True, text=True, timeout=300, cwd=ROOT)


def assert_refused(result: subprocess.CompletedProcess, code: int, *words: str) -> str:
    """A refusal: exit status ``code``, no traceback, one error line (the last of stderr, after
    argparse's usage for a bad argument; the only one otherwise) holding ``words``."""
    assert result.returncode == code, (result.returncode, result.stdout, result.stderr)
    assert "Traceback" not in result.stderr, result.stderr
    lines = result.stderr.strip().splitlines()
    errors = [line for line in lines if "error:" in line]
    assert len(errors) == 1 and errors[0] == lines[-1], result.stderr
    if code == 1:  # not an argument: no usage, the line alone
        assert len(lines) == 1, result.stderr
    for word in words:
        assert word in errors[0], errors[0]
    return errors[0]


@pytest.mark.parametrize(
    "tool, args, words",
    [
        ("check", ["ck.pt", "w.bin", "--tolerance", "nan"], ["--tolerance", "finite"]),
        ("check", ["ck.pt", "w.bin", "--tolerance", "inf"], ["--tolerance", "finite"]),
        ("check", ["ck.pt", "w.bin", "--tolerance=-1e-5"], ["--tolerance", ">= 0"]),
        ("check", ["ck.pt", "w.bin", "--threads", "0"], ["--threads"]),
        ("check_onnx", ["w.bin", "--tolerance", "nan"], ["--tolerance", "finite"]),
        ("bench_batch", ["--rounds", "0"], ["--rounds", "at least 1"]),
        ("bench_batch", ["--level", "0"], ["--level"]),
        ("bench_batch", ["--threads", "0"], ["--threads"]),
        ("soak", ["--threads", "0"], ["--threads", "at least 1"]),
        ("soak", ["--model-threads", "0"], ["--model-threads"]),
        ("soak", ["--minutes", "0"], ["--minutes", "positive"]),
        ("soak", ["--minutes", "nan"], ["--minutes"]),
        ("soak", ["--cases", "0"], ["--cases"]),
        ("soak", ["--seed=-1"], ["--seed"]),
        ("bench_distributed", ["--threads", "0"], ["--threads"]),
        ("bench_distributed", ["--images", "0"], ["--images", "at least 10"]),
        ("bench_distributed", ["--size", "big"], ["--size"]),
        ("fuzz", ["onnx", "--runs", "0"], ["--runs"]),
        ("fuzz", ["ppm", "--seconds=-3"], ["--seconds"]),
    ],
)
def test_bad_arguments_are_refused_by_argparse(tool, args, words):
    """Refused before anything is loaded: the files named need not exist."""
    assert_refused(run_tool(tool, *args), 2, *words)


@pytest.mark.parametrize(
    "tool, args",
    [
        ("bench_batch", [MISSING, "--rounds", "1"]),
        ("soak", ["--weights", MISSING, "--minutes", "0.01"]),
        ("bench_distributed", ["--weights", MISSING]),
    ],
)
def test_unreadable_weights_are_one_line(tool, args):
    line = assert_refused(run_tool(tool, *args), 1)
    # bench_distributed may stop at a missing ray first; either way the line says what to do
    assert MISSING in line or "pip install" in line


def test_levels_beyond_the_model_are_refused(weights_file):
    """A level the model has no output at used to fail every run (an AssertionError in
    bench_batch, nothing measured and exit 0 or a ZeroDivisionError in bench)."""
    weights = weights_file()
    assert_refused(run_tool("bench_batch", weights, "--level", "9"), 2, "--level 9", "1..6")
    pytest.importorskip("skimage")  # bench.py's input is the sample photograph
    result = run_tool(
        "bench", weights, "--runtimes", "engine", "--levels", "1", "9", "--size", "64x128"
    )
    assert_refused(result, 2, "--levels [9]", "1..6")


def test_bench_distributed_refuses_a_size_the_model_cannot_run():
    pytest.importorskip("ray")
    assert_refused(run_tool("bench_distributed", "--size", "100x100"), 2, "multiples of")


def test_fuzz_without_atheris_says_how_to_install_it(tmp_path):
    """Without atheris a Python target stops before making seeds or folders (it used to make
    the seeds, then die in the worker with ModuleNotFoundError)."""
    work = tmp_path / "work"
    # atheris hidden even where it is installed: find_spec gives None for a None module
    hide = (
        "import runpy, sys; sys.modules['atheris'] = None; sys.argv = sys.argv[1:]; "
        "runpy.run_path(sys.argv[0], run_name='__main__')"
    )
    result = run_tool("fuzz", "onnx", "--runs", "5", "--work", str(work), code=hide)
    assert_refused(result, 2, "atheris", "pip install atheris")
    assert not work.exists()


# ------------------------------------------------------------------------- check.py tolerance


@pytest.fixture(scope="module")
def checkpoint_and_weights(tmp_path_factory):
    """A small PyTorch checkpoint and the weights.bin converted from it."""
    torch = pytest.importorskip("torch")
    from pydnet_engine import torch_reference as ref
    from pydnet_engine.importers.torch import convert_checkpoint

    desc = Descriptor(
        num_levels=2, encoder_channels=(4, 8), decoder_channels=(8, 4, 4, 2),
        upsampler_channels=2, input_height=32, input_width=64,
    )  # fmt: skip
    root = tmp_path_factory.mktemp("check")
    torch.manual_seed(3)
    ckpt, weights = root / "ck.pt", root / "w.bin"
    torch.save(ref.PyDNet.from_descriptor(desc).state_dict(), ckpt)
    convert_checkpoint(ckpt, weights, padding="torch", input_size=(32, 64))
    image = root / "image.png"
    from PIL import Image

    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 256, (40, 70, 3), dtype=np.uint8)).save(image)
    return str(ckpt), str(weights), str(image)


def test_check_tolerance_zero_is_a_tolerance(checkpoint_and_weights):
    """--tolerance 0 used to mean the default (`args.tolerance or default`): float32 against
    float64 is never exact, so 0 must fail where the default passes."""
    ckpt, weights, image = checkpoint_and_weights
    common = [ckpt, weights, "--image", image, "--conv", "im2col", "--threads", "1"]
    passed = run_tool("check", *common)
    assert passed.returncode == 0 and passed.stdout.splitlines()[-1] == "OK", passed.stdout
    strict = run_tool("check", *common, "--tolerance", "0")
    assert strict.returncode == 1, (strict.stdout, strict.stderr)
    assert strict.stdout.splitlines()[-1] == "FAIL"
    assert "ABOVE TOLERANCE: level 1 im2col" in strict.stdout and "> 0" in strict.stdout
