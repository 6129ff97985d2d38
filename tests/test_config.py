"""``--config`` files: one per row of the paper's tables, flags override them, the resolved file reads back."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from rgbhs.cli import build_parser, parse_command_line, resolve_args
from rgbhs.config import read_config_file, write_resolved_config

pytest.importorskip("yaml")

CONFIGS = Path(__file__).resolve().parent.parent / "examples" / "configs"
# Each table row's file against the flags that README / docs/ms2.md gave for it before the files existed.
ROWS = {
    "t1_rgbhs_mono.yaml": [],
    "t1_rgbhs_stereo.yaml": ["--mode", "stereo"],
    "t3_mscrf_vits.yaml": ["--mode", "stereo", "--no-distill", "--backbone", "vit_small_patch16_dinov3"],
    "t3_mscrf_vitb.yaml": ["--mode", "stereo", "--no-distill", "--backbone", "vit_base_patch16_dinov3"],
    "t3_mscrf_vitl.yaml": ["--mode", "stereo", "--no-distill", "--backbone", "vit_large_patch16_dinov3"],
    "t4_map_only.yaml": ["--mode", "stereo", "--verification", "none", "--no-latent"],
    "t4_latent_only.yaml": ["--mode", "stereo", "--verification", "none", "--no-map"],
    "t4_both.yaml": ["--mode", "stereo", "--verification", "none"],
    "t5_without_verification.yaml": ["--mode", "stereo", "--verification", "none"],
    "t5_with_verification.yaml": ["--mode", "stereo"],
    "t2_clean_mono.yaml": ["--depth-folder", "SET_THE_CLEAN_DEPTH_FOLDER"],
}
IGNORED = {"config", "explicit", "from_config", "output_dir", "teacher_backbone"}


def _resolved(argv: list[str]) -> dict:
    args = resolve_args(parse_command_line(argv))
    return {k: v for k, v in vars(args).items() if k not in IGNORED}


def test_every_config_file_is_a_row_that_is_tested() -> None:
    assert {p.name for p in CONFIGS.glob("*.yaml")} == set(ROWS) | {"paper.yaml", "t6_profile.yaml"}


@pytest.mark.parametrize("name", sorted(ROWS))
def test_a_table_row_file_resolves_to_the_documented_flags(name: str, tmp_path: Path) -> None:
    common = ["--data-root", str(tmp_path)]
    from_file = _resolved(["--config", str(CONFIGS / name), *common])
    from_flags = _resolved([*ROWS[name], *common])
    assert from_file == from_flags
    assert resolve_args(parse_command_line(["--config", str(CONFIGS / name), *common])).teacher_backbone == (
        "vit_base_patch16_dinov3"
    )  # the teacher of every row is ViT-B/16


def test_flags_override_the_file_and_the_file_overrides_defaults(tmp_path: Path) -> None:
    args = resolve_args(
        parse_command_line(
            ["--config", str(CONFIGS / "t4_map_only.yaml"), "--data-root", str(tmp_path), "--lr", "3e-4"]
        )
    )
    assert args.lr == 3e-4 and args.no_latent is True and args.verification == "none" and args.mode == "stereo"
    assert args.output_dir == Path("runs/t4_map")


def test_bad_files_are_refused_with_what_is_wrong(tmp_path: Path) -> None:
    cases = {
        "lambda-mapp: 0.5\n": "unknown key",
        "mode: trinocular\n": "mode must be one of",
        "no-map: yes please\n": "switch",
        "img-size: 256\n": "list of 2",
        "lr: fast\n": "takes a number, got .fast.",
        "- 1\n- 2\n": "mapping",
    }
    for number, (text, message) in enumerate(cases.items()):
        path = tmp_path / f"bad{number}.yaml"
        path.write_text(text)
        with pytest.raises(ValueError, match=message):
            parse_command_line(["--config", str(path)])
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    with pytest.raises(ValueError, match="include it again"):
        read_config_file(tmp_path / "a.yaml")
    with pytest.raises(FileNotFoundError, match="no such file"):
        parse_command_line(["--config", str(tmp_path / "missing.yaml")])


def test_the_resolved_configuration_reads_back_as_the_same_run(tmp_path: Path) -> None:
    argv = ["--config", str(CONFIGS / "t4_latent_only.yaml"), "--data-root", str(tmp_path), "--epochs", "3"]
    args = resolve_args(parse_command_line(argv))
    written = tmp_path / "config.yaml"
    write_resolved_config(args, build_parser(), written)
    again = resolve_args(parse_command_line(["--config", str(written)]))
    # not recorded: the folder (the file's own; issue 25 S2) and which flags came from a file rather than typed
    skip = {"config", "explicit", "from_config", "output_dir"}
    assert {k: v for k, v in vars(again).items() if k not in skip} == {
        k: v for k, v in vars(args).items() if k not in skip
    }
    assert isinstance(again, argparse.Namespace) and again.epochs == 3


# Help texts whose [bracket] describes its default in words (or by another flag) rather than naming a value.
DESCRIBED = {"teacher_backbone", "preset", "teacher_kwargs", "weights_prefix", "teacher_weights_prefix", "amp"}
DESCRIBED |= {"align_layers", "output_dir"}


def test_every_bracketed_default_in_help_is_what_a_run_resolves_to(tmp_path: Path) -> None:
    """The [default] at the end of each flag's help is the value resolve_args gives when the flag is not given (mono,
    stereo, --synthetic); the model's own default where resolve_args leaves None (the network's config fills it)."""
    from rgbhs.build import model_config
    from rgbhs.synthetic import prepare

    parser = build_parser()
    mono = resolve_args(parser.parse_args(["--data-root", str(tmp_path)]))
    stereo = resolve_args(parser.parse_args(["--data-root", str(tmp_path), "--mode", "stereo"]))
    synthetic = resolve_args(parser.parse_args(["--synthetic"]))
    elsewhere = {
        "matching_features": model_config(stereo).matching_features,
        "data_cache": prepare.SYNTHETIC_DATA_CACHE.as_posix(),
        "teacher_cache": prepare.SYNTHETIC_TEACHER_CACHE.as_posix(),
    }

    def same(text: str, dest: str, args: argparse.Namespace) -> bool:
        value = getattr(args, dest) if getattr(args, dest) is not None else elsewhere[dest]
        if isinstance(value, tuple):
            return text.split() == [str(v) for v in value]
        return float(text) == value if isinstance(value, float) else text == str(value)

    checked = []
    for action in parser._actions:
        bracket = re.search(r"\[([^\[\]]+)\]$", action.help or "")
        if bracket is None or action.dest in DESCRIBED:
            continue
        text, _, synthetic_text = bracket[1].partition("; --synthetic ")
        if synthetic_text:
            assert same(synthetic_text, action.dest, synthetic), (action.dest, synthetic_text)
        per_mode = re.fullmatch(r"(\S+) mono, (\S+) stereo", text)
        if per_mode:
            assert same(per_mode[1], action.dest, mono) and same(per_mode[2], action.dest, stereo), action.dest
        elif action.dest != "workers":  # [the CPUs of the process's affinity ...]: rgbhs.data.loader's own tests
            assert same(text.removesuffix(", torch's default"), action.dest, mono), (action.dest, text)
        checked.append(action.dest)
    assert len(checked) == 24, checked  # every bracket that names a value was compared


def test_config_values_get_the_command_lines_type_checks(tmp_path: Path) -> None:
    """A float for an integer flag is refused as on the command line (at fc1e028 `epochs: 2.5` reached the training
    and died in a TypeError, and `img-size: [32.7, 64]` became 32 without a word); integers and floats that the
    command line takes still read as the same values."""
    refused = {
        "epochs: 2.5\n": r"--config: epochs: takes an integer, as --epochs on the command line does, got 2\.5",
        "workers: 1.9\n": "workers: takes an integer",
        "seed: 1.5\n": "seed: takes an integer",
        "img-size: [32.7, 64]\n": r"img_size: takes an integer, as --img-size on the command line does, got 32\.7",
        "epochs: true\n": r"epochs \(--epochs\) takes an integer, got True",
        "lr: [1, 2]\n": r"lr \(--lr\) takes a number, got \[1, 2\]",
    }
    for number, (text, message) in enumerate(refused.items()):
        path = tmp_path / f"bad{number}.yaml"
        path.write_text(text)
        with pytest.raises(ValueError, match=message):
            parse_command_line(["--config", str(path)])
    good = tmp_path / "good.yaml"
    good.write_text("epochs: 3\nimg-size: [32, 64]\nlr: 1.0e-4\nlambda-map: 1\nlabelled-fraction: 0.0625\n")
    args = parse_command_line(["--config", str(good)])
    assert (args.epochs, args.img_size, args.lr, args.lambda_map) == (3, [32, 64], 1e-4, 1.0)
    assert isinstance(args.lambda_map, float) and args.labelled_fraction == 0.0625


def test_a_base_that_is_not_a_file_name_is_refused_with_what_it_takes(tmp_path: Path) -> None:
    """`base: 5` (at fc1e028 a TypeError traceback from inside the reader) names what base takes."""
    for number, text in enumerate(("base: 5\n", "base: [a.yaml, 3]\n", "base: {a: 1}\n")):
        path = tmp_path / f"run{number}.yaml"
        path.write_text(text)
        with pytest.raises(ValueError, match=r"base must be a file name or a list of file names .* got "):
            read_config_file(path)
