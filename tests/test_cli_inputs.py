"""What a --config file and the command line give together (issue 25): a switch the file sets can be turned off,
flags of a run's own config.yaml are not typed flags on --resume, and a new run never replaces another run's
folder without --overwrite."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import pytest

from rgbhs.cli import build_parser, parse_command_line, resolve_args
from rgbhs.config import RUN_FILES, check_output_dir, read_config_file, write_resolved_config

pytest.importorskip("yaml")


def test_a_switch_set_by_a_config_file_is_turned_off_on_the_command_line(tmp_path: Path) -> None:
    """`no-distill: true` in a file and `--distill` typed: no distillation is off (at fc1e028 `--distill` was a usage
    error, and so the docs' "flags override the file" was false for every switch)."""
    config = tmp_path / "t3.yaml"
    config.write_text("no-distill: true\nno-map: true\nsynthetic: true\n")
    base = ["--config", str(config)]
    assert resolve_args(parse_command_line(base)).no_distill is True
    args = resolve_args(parse_command_line([*base, "--distill", "--map"]))
    assert args.no_distill is False and args.no_map is False and args.synthetic is True
    assert parse_command_line([*base, "--no-synthetic", "--data-root", str(tmp_path)]).synthetic is False
    # every switch has its opposite, on the same dest, and neither given leaves the file's value
    parser = build_parser()
    switches = [a for a in parser._actions if a.nargs == 0 and a.const is True]
    for switch in switches:
        flag = switch.option_strings[0]
        opposite = "--" + flag[5:] if flag.startswith("--no-") else "--no-" + flag[2:]
        assert getattr(parser.parse_args([opposite]), switch.dest) is False, opposite
        assert getattr(parser.parse_args([]), switch.dest) is None
    assert len(switches) >= 10


def _resume_tree(tmp_path: Path) -> tuple[Path, Path]:
    (tmp_path / "run").mkdir()
    last, weights = tmp_path / "run" / "last.pt", tmp_path / "dinov3.pth"
    last.write_bytes(b"")
    weights.write_bytes(b"")
    return last, weights


def test_resume_with_the_runs_config_does_not_count_its_weights_as_typed(tmp_path: Path) -> None:
    """`--resume <run>/last.pt --config <run>/config.yaml`: the file's weights are not refused (at fc1e028: "--weights
    ... with --resume", a flag the user never typed); a typed --weights still is."""
    last, weights = _resume_tree(tmp_path)
    config = tmp_path / "run" / "config.yaml"
    config.write_text(f"data-root: {tmp_path}\nweights: {weights}\nlr: 0.0001\n")
    saved = {"mode": "mono", "lr": 1e-4}
    args = resolve_args(parse_command_line(["--resume", str(last), "--config", str(config)]), saved)
    assert args.weights == weights and args.resume == last
    with pytest.raises(ValueError, match=r"--weights .* with --resume: the student's weights come from"):
        resolve_args(
            parse_command_line(["--resume", str(last), "--config", str(config), "--weights", str(weights)]), saved
        )


def _finished_run(folder: Path, argv: list[str]) -> None:
    parser = build_parser()
    folder.mkdir(parents=True)
    write_resolved_config(resolve_args(parser.parse_args(argv)), parser, folder / "config.yaml")
    for name in ("student.pt", "metrics.json"):
        (folder / name).write_bytes(b"")


def test_a_new_run_never_replaces_another_run_without_overwrite(tmp_path: Path) -> None:
    """A folder holding a run of another configuration is refused, naming what differs and the three ways on; the
    same configuration again is a rerun (allowed, said); --overwrite replaces it (said)."""
    folder = tmp_path / "A"
    argv = ["--synthetic", "--epochs", "1", "--output-dir", str(folder)]
    _finished_run(folder, argv)
    parser = build_parser()
    other = resolve_args(parser.parse_args([*argv, "--lr", "0.002"]))
    with pytest.raises(ValueError) as refused:
        check_output_dir(other, parser, folder)
    assert str(refused.value) == (
        f"--output-dir {folder} holds another run (student.pt, metrics.json; lr 0.0005 there, 0.002 here): this run "
        f"would overwrite it. Give this run a folder of its own (--output-dir NEW_FOLDER), continue that run "
        f"(--resume {folder / 'last.pt'}), or pass --overwrite to replace it"
    )
    same = resolve_args(parser.parse_args(argv))
    assert check_output_dir(same, parser, folder) == (
        f"{folder} holds a run of this same configuration: running it again replaces its files"
    )
    forced = resolve_args(parser.parse_args([*argv, "--lr", "0.002", "--overwrite"]))
    assert "--overwrite: replacing the run in" in check_output_dir(forced, parser, folder)
    assert check_output_dir(other, parser, tmp_path / "fresh") is None
    (folder / "config.yaml").unlink()  # files of a run whose configuration is unknown: refused as well
    with pytest.raises(ValueError, match="its config.yaml is missing"):
        check_output_dir(same, parser, folder)
    assert set(RUN_FILES) == {"student.pt", "metrics.json", "best.pt", "last.pt"}


def test_a_resolved_config_does_not_carry_its_folder_and_overwrite_is_never_read_from_a_file(tmp_path: Path) -> None:
    """config.yaml names no output-dir (so `--config runs/A/config.yaml --lr 0.002` does not target runs/A; at
    fc1e028 it trained into runs/A and replaced its student.pt, best.pt, last.pt and metrics.json), and a file
    cannot say overwrite."""
    folder = tmp_path / "A"
    _finished_run(folder, ["--synthetic", "--output-dir", str(folder)])
    assert "output-dir" not in read_config_file(folder / "config.yaml")
    assert parse_command_line(["--config", str(folder / "config.yaml"), "--lr", "0.002"]).output_dir is None
    bad = tmp_path / "bad.yaml"
    bad.write_text("overwrite: true\n")
    with pytest.raises(ValueError, match="overwrite is not read from a file .* pass --overwrite on the command line"):
        parse_command_line(["--config", str(bad)])
    with contextlib.redirect_stdout(io.StringIO()) as shown:
        with pytest.raises(SystemExit):
            build_parser().parse_args(["--help"])
    assert "--overwrite" in shown.getvalue() and "--distill" in shown.getvalue()
