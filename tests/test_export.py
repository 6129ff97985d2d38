"""examples/export.py: ONNX (onnxruntime) and torch.export parity with eager PyTorch for the tiny mono and stereo
models, the dynamic batch, the calibration inputs, the non-zero exit above the tolerance, and the ONNX line of
``train_ms2.py --profile``.

Each export traces the whole network (tens of seconds on 2 cores), so these tests are marked slow and export each
model once.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import types
from pathlib import Path

import numpy as np
import pytest
import torch

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from rgbhs import checkpoint as ckpts  # noqa: E402
from rgbhs import export, export_cli, predict  # noqa: E402
from rgbhs import run as train_ms2  # noqa: E402
from rgbhs.models.config import MSCRFConfig  # noqa: E402
from rgbhs.models.mscrf import build_mscrf  # noqa: E402

NET = (32, 64)
PARITY = re.compile(r"parity (.+?) vs eager PyTorch .*?depth max abs (\S+) m, max rel (\S+)(.*)-> (OK|FAILED)")


def _student(path: Path, stereo: bool) -> Path:
    torch.manual_seed(3)
    overrides = {"img_size": NET, "stereo": stereo, **({"max_disp": 32} if stereo else {})}
    model = build_mscrf(MSCRFConfig.preset("tiny", **overrides))
    # A few training-mode forwards give BatchNorm non-trivial running statistics, as a trained model has.
    model.train()
    with torch.no_grad():
        for _ in range(3):
            x = torch.randn(4, 3, *NET) * 1.5 + 0.3
            model(x, torch.roll(x, -2, dims=-1), 0.3, 40.0) if stereo else model(x)
    mode = "stereo" if stereo else "mono"
    settings = {"depth_folder": "depth_filtered", "median_scaling": False, "seed": 0, "synthetic": True}
    args = types.SimpleNamespace(mode=mode, img_size=NET, **settings)
    torch.save(ckpts.student_checkpoint(model.eval(), args, {"epoch": 1}), path)
    return path


def _run(argv: list[str]) -> tuple[int, str]:
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        status = export_cli.main(argv)
    return status, buffer.getvalue()


def _eager(model: torch.nn.Module, inputs: tuple[torch.Tensor, ...]) -> tuple[np.ndarray, ...]:
    with torch.no_grad():
        out = export.wrap_for_export(model)(*inputs)
    return tuple(y.numpy() for y in (out if isinstance(out, tuple) else (out,)))


@pytest.mark.slow
def test_mono_onnx_and_program_match_eager_and_exit_nonzero_above_tolerance(tmp_path: Path, one_thread):
    ckpt = _student(tmp_path / "student.pt", stereo=False)
    # A tolerance no float32 program meets: the command still writes both files, prints the differences, exits 1.
    status, stdout = _run(["--checkpoint", str(ckpt), "--rtol", "1e-30"])
    rows = {m.group(1): m for m in PARITY.finditer(stdout)}
    assert set(rows) == {"onnxruntime (CPU)", "torch.export program"}, stdout
    onnx_rel = float(rows["onnxruntime (CPU)"].group(3))
    assert status == 1 and rows["onnxruntime (CPU)"].group(5) == "FAILED" and 0 < onnx_rel < 1e-4
    onnx_path, program_path = tmp_path / "student.onnx", tmp_path / "student.pt2"
    onnx.checker.check_model(str(onnx_path))
    meta = {p.key: p.value for p in onnx.load(str(onnx_path), load_external_data=False).metadata_props}
    assert meta["mode"] == "mono" and meta["img_size"] == "32 64" and meta["depth_unit"] == "metres"

    # Our own check on other inputs and a batch size the export never saw: real preprocessed thermal images.
    model, _ = predict.load_student(ckpt)
    rng = np.random.default_rng(0)
    raws = [rng.normal(4000, 300, (40, 88)).cumsum(axis=1) / 50 for _ in range(3)]
    x = torch.stack([predict.preprocess(raw, NET) for raw in raws])
    (want,) = _eager(model, (x,))
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    (graph_input,) = session.get_inputs()
    assert graph_input.name == "thermal" and isinstance(graph_input.shape[0], str)  # a symbolic batch dimension
    assert graph_input.shape[1:] == [3, *NET]
    (got,) = session.run(["depth"], {"thermal": x.numpy()})
    assert got.shape == (3, 1, *NET)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    program = torch.export.load(str(program_path)).module()
    with torch.no_grad():
        np.testing.assert_allclose(program(x).numpy(), want, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_stereo_onnx_takes_the_calibration_as_inputs(tmp_path: Path, one_thread):
    ckpt = _student(tmp_path / "student.pt", stereo=True)
    out = tmp_path / "exported" / "stereo"
    status, stdout = _run(["--checkpoint", str(ckpt), "--format", "onnx", "--output", str(out)])
    rows = {m.group(1): m for m in PARITY.finditer(stdout)}
    assert status == 0 and set(rows) == {"onnxruntime (CPU)"} and rows["onnxruntime (CPU)"].group(5) == "OK"
    assert "disparity max abs" in rows["onnxruntime (CPU)"].group(4)
    assert not out.with_suffix(".pt2").exists()  # --format onnx only

    model, _ = predict.load_student(ckpt)
    session = ort.InferenceSession(str(out.with_suffix(".onnx")), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["left", "right", "baseline", "fx"]
    torch.manual_seed(5)
    left = torch.randn(3, 3, *NET)
    inputs = (left, torch.roll(left, -3, dims=-1), torch.tensor([0.3, 0.2, 0.5]), torch.tensor([40.0, 60.0, 25.0]))
    want_depth, want_disp = _eager(model, inputs)
    feeds = dict(zip(["left", "right", "baseline", "fx"], (t.numpy() for t in inputs), strict=True))
    got_depth, got_disp = session.run(["depth", "disparity"], feeds)
    np.testing.assert_allclose(got_disp, want_disp, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(got_depth, want_depth, rtol=1e-4, atol=1e-5)
    # The calibration is an input, not a constant: depth = baseline * fx / disparity per image (clamped as in
    # mscrf.disparity_to_depth).
    scale = (inputs[2] * inputs[3]).numpy()[:, None, None, None]
    np.testing.assert_allclose(got_depth, np.clip(scale / np.maximum(got_disp, 1e-6), 1e-3, 80.0), rtol=1e-4)


@pytest.mark.slow
def test_profile_reports_onnx_next_to_eager(tmp_path: Path, one_thread):
    flags = ["--profile", "--preset", "tiny", "--backbone", "vit_small_patch16_dinov3", "--img-size", "32", "64"]
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        assert train_ms2.main([*flags, "--output-dir", str(tmp_path)]) == 0
    line = r"ONNX \(CPU\) +[\d.]+ ms per image with onnxruntime vs [\d.]+ ms eager PyTorch"
    assert re.search(line, buffer.getvalue()), buffer.getvalue()
    got = json.loads((tmp_path / "profile.json").read_text())
    assert got["onnx_cpu_ms_per_image"] > 0 and got["eager_cpu_ms_per_image"] > 0 and got["threads"] == 1
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        train_ms2.main([*flags, "--output-dir", str(tmp_path / "b"), "--no-onnx"])
    assert "ONNX         skipped (--no-onnx)" in buffer.getvalue()
    assert "onnx_cpu_ms_per_image" not in json.loads((tmp_path / "b" / "profile.json").read_text())


def test_output_with_a_format_suffix_is_not_doubled() -> None:
    """``--output x.onnx`` wrote ``x.onnx.onnx``; a suffix that is no export format stays part of the stem."""
    assert export_cli.output_stem("out/x.onnx", "run/student.pt") == Path("out/x")
    assert export_cli.output_stem("out/x.pt2", "run/student.pt") == Path("out/x")
    assert export_cli.output_stem("out/model.v2", "run/student.pt") == Path("out/model.v2")
    assert export_cli.output_stem(None, "run/best.pt") == Path("run/best")
