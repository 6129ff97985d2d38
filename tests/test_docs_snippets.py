"""Every fenced Python block of README.md and docs/*.md runs, each in its own process, so no snippet can drift.

Discovery is generic: every block opened with a ``python`` fence, in every ``docs/*.md`` and the README (shell blocks
are not run). A block may be preceded by one HTML comment (blank lines allowed in between) that tells the test how
to run it, invisible in the rendered page:

- ``<!-- snippet: prelude=NAME -->``: run :data:`PRELUDES` ``[NAME]`` first; it defines small stand-ins for the names
  a fragment assumes (your model, your loader, maps you extracted).
- ``<!-- snippet: torchrun=2 -->``: run under ``torchrun --nproc_per_node=2`` (gloo on CPU). Options combine.
- ``<!-- snippet: skip reason=... -->``: not run; the reason is required and shown as the pytest skip reason
  (``pytest -rs``), so the count of skipped snippets is in every summary line.

Every block runs at small sizes: :data:`SMALL` replaces the 256 x 640 image size of the docs by 64 x 160 (and the
matching 16 x 40 token grid by 4 x 10) before it runs.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SOURCES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SMALL = (("256, 640", "64, 160"), ("(16, 40)", "(4, 10)"), ("16 * 40", "4 * 10"))
_FENCE = re.compile(r"^```(\w*)\s*$")
_MARKER = re.compile(r"^<!--\s*snippet:\s*(.*?)\s*-->\s*$")

_IMPORTS = """
import timm
import torch
from torch import nn

from thermo_distill import HierarchicalSupervision
"""

_DEPTHNET = (
    _IMPORTS
    + '''

class DepthNet(nn.Module):
    """Stand-in for the first example's model: a small ViT encoder and a toy head on its last block."""

    def __init__(self, width: int = 32, depth: int = 2) -> None:
        super().__init__()
        self.encoder = timm.create_model(
            "vit_small_patch16_dinov3", pretrained=False, num_classes=0, embed_dim=width, depth=depth, num_heads=2
        )
        self.head = nn.Conv2d(width, 1, kernel_size=1)

    def forward(self, thermal: torch.Tensor) -> torch.Tensor:
        last = len(self.encoder.blocks) - 1
        maps = self.encoder.forward_intermediates(thermal, indices=[last], intermediates_only=True)
        return nn.functional.interpolate(self.head(maps[-1]).relu(), size=thermal.shape[-2:], mode="bilinear")


def depth_loss(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    return nn.functional.l1_loss(pred, gt)
'''
)

PRELUDES = {
    "imports": _IMPORTS,
    # usage.md "Normalized RGB input": the model and teacher of the first example.
    "loop": _DEPTHNET
    + """
model = DepthNet()
teacher = timm.create_model("vit_small_patch16_dinov3", pretrained=False, num_classes=0, embed_dim=32, depth=2,
                            num_heads=2)
""",
    # usage.md "Stereo views": a wrapped model and a stereo batch.
    "stereo": _DEPTHNET
    + """
model = DepthNet()
teacher = timm.create_model("vit_small_patch16_dinov3", pretrained=False, num_classes=0, embed_dim=32, depth=2,
                            num_heads=2)
hs = HierarchicalSupervision(teacher, model.encoder)
thermal_left, thermal_right = torch.rand(2, 3, 64, 160), torch.rand(2, 3, 64, 160)
rgb_left, rgb_right = torch.rand(2, 3, 64, 160) * 255, torch.rand(2, 3, 64, 160) * 255
gt_left, gt_right = torch.rand(2, 1, 64, 160) * 80, torch.rand(2, 1, 64, 160) * 80
""",
    # usage.md "DDP with torchrun": the first example's DepthNet and a loader of (thermal, rgb, gt) batches.
    "ddp": _DEPTHNET
    + """
loader = [(torch.rand(2, 3, 64, 160), torch.rand(2, 3, 64, 160) * 255, torch.rand(2, 1, 64, 160) * 80)
          for _ in range(3)]  # 3 steps: the unused-parameter error of DDP came at the second
""",
    # README "Usage": the user's model class, loss and loader (with a confidence).
    "readme_loop": _IMPORTS
    + '''

class MyThermalDepthNet(nn.Module):
    """Stand-in for the user's depth network around the given encoder."""

    def __init__(self, encoder: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        self.head = nn.Conv2d(encoder.embed_dim, 1, kernel_size=1)

    def forward(self, thermal: torch.Tensor) -> torch.Tensor:
        last = self.encoder.forward_intermediates(thermal, indices=1, intermediates_only=True)[-1]
        return nn.functional.interpolate(self.head(last), size=thermal.shape[-2:], mode="bilinear")


def depth_loss(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    return nn.functional.l1_loss(pred, gt)


loader = [(torch.rand(2, 3, 64, 160), torch.rand(2, 3, 64, 160) * 255, torch.rand(2, 1, 64, 160) * 80,
           torch.rand(2))]
''',
    # README "The losses alone": maps the user extracted and an 8-bit RGB batch.
    "maps": """
import torch

student_maps = [torch.randn(2, 32, 4, 10, requires_grad=True) for _ in range(3)]
teacher_maps = [torch.randn(2, 32, 4, 10) for _ in range(3)]
rgb_uint8 = torch.randint(0, 256, (2, 3, 64, 160), dtype=torch.uint8)
""",
}


@dataclass
class Snippet:
    path: Path
    line: int
    code: str
    options: dict[str, str]

    @property
    def name(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def _options(text: str) -> dict[str, str]:
    if text.startswith("skip"):
        reason = text[len("skip") :].strip()
        return {"skip": reason[len("reason=") :].strip() if reason.startswith("reason=") else ""}
    out = {}
    for token in text.split():
        key, _, value = token.partition("=")
        out[key] = value
    return out


def discover(paths=SOURCES) -> list[Snippet]:
    """The ``python`` blocks of the given markdown files, with the options of the comment before each."""
    found = []
    for path in paths:
        lines = path.read_text(encoding="utf-8").splitlines()
        inside, start, body, language = False, 0, [], ""
        for number, line in enumerate(lines, 1):
            fence = _FENCE.match(line)
            if not inside and fence:
                inside, start, body, language = True, number, [], fence.group(1)
                continue
            if inside and line.startswith("```"):
                inside = False
                if language == "python":
                    options: dict[str, str] = {}
                    back = start - 2
                    while back >= 0 and not lines[back].strip():
                        back -= 1
                    if back >= 0 and (marker := _MARKER.match(lines[back].strip())):
                        options = _options(marker.group(1))
                    found.append(Snippet(path, start, "\n".join(body) + "\n", options))
                continue
            if inside:
                body.append(line)
    return found


SNIPPETS = discover()


def test_discovery_finds_blocks_and_every_marker_is_understood():
    assert len(SNIPPETS) >= 12, [s.name for s in SNIPPETS]  # README 2 + usage.md 10 at the time of writing
    for snippet in SNIPPETS:
        unknown = set(snippet.options) - {"prelude", "torchrun", "skip"}
        assert not unknown, f"{snippet.name}: unknown snippet option(s) {sorted(unknown)}"
        if "skip" in snippet.options:
            assert snippet.options["skip"], f"{snippet.name}: a skipped snippet needs reason=..."
        if "prelude" in snippet.options:
            assert snippet.options["prelude"] in PRELUDES, f"{snippet.name}: no prelude {snippet.options['prelude']!r}"
    skipped = [s for s in SNIPPETS if "skip" in s.options]
    print(
        f"\n{len(SNIPPETS)} Python snippets, {len(skipped)} skipped: "
        + "; ".join(f"{s.name} ({s.options['skip']})" for s in skipped)
    )


def test_discovery_reads_markers_and_ignores_shell_blocks(tmp_path):
    page = tmp_path / "page.md"
    page.write_text(
        "text\n```bash\necho no\n```\n<!-- snippet: skip reason=needs a GPU -->\n\n```python\nx = 1\n```\n"
        "<!-- snippet: prelude=maps torchrun=2 -->\n```python\ny = 2\n```\n```python\nz = 3\n```\n"
    )
    page_snippets = discover([page])
    assert [s.code for s in page_snippets] == ["x = 1\n", "y = 2\n", "z = 3\n"]
    assert [s.options for s in page_snippets] == [{"skip": "needs a GPU"}, {"prelude": "maps", "torchrun": "2"}, {}]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(ROOT / "examples"), env.get("PYTHONPATH", "")])
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return env


@pytest.mark.slow
@pytest.mark.parametrize("snippet", SNIPPETS, ids=[s.name for s in SNIPPETS])
def test_snippet_runs(snippet: Snippet, tmp_path):
    if "skip" in snippet.options:
        pytest.skip(f"{snippet.name}: {snippet.options['skip']}")
    code = snippet.code
    for big, small in SMALL:
        code = code.replace(big, small)
    prelude = PRELUDES.get(snippet.options.get("prelude", ""), "")
    script = tmp_path / "snippet.py"
    script.write_text(
        f"# {snippet.name}\nimport torch\ntorch.set_num_threads(1)\n{prelude}\n# --- the snippet ---\n{code}"
    )
    if "torchrun" in snippet.options:
        nproc = snippet.options["torchrun"] or "2"
        command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}"]
        command.append(str(script))
    else:
        command = [sys.executable, str(script)]
    result = subprocess.run(command, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, (
        f"{snippet.name} failed (exit {result.returncode}):\n{result.stdout[-3000:]}\n{result.stderr[-6000:]}"
    )
