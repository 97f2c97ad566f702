"""What a run says on stderr: progress bars only on a terminal, one line per stage elsewhere,
nothing with --quiet, each data note once per sequence; and every subcommand's --help."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import pytest
from in_process import scenecl

from scenecl.benchmark.cli.entry import COMMANDS, build_parser
from scenecl.benchmark.data import scannet
from scenecl.benchmark.data.splits import adaptation_split
from scenecl.benchmark.runtime.progress import Progress

TINY = ["synthetic.pretrain_rooms=2", "synthetic.pretrain_frames_per_room=2",
        "synthetic.adaptation_scenes=1", "synthetic.sequences_per_scene=1",
        "synthetic.frames_per_sequence=5", "synthetic.workers=1"]


def stderr_of(capfd, *args: str, cwd: Path) -> tuple[int, str]:
    """The command with its stderr a file, not a terminal: (exit code, stderr). A progress
    bar's \\r redraws would be there as written."""
    p = scenecl(capfd, *args, cwd=cwd, env={"TQDM_DISABLE": None})
    assert "\r" not in p.stderr, p.stderr[-300:]
    return p.returncode, p.stderr


def test_a_stage_off_a_terminal_says_one_line_and_no_bar(tmp_path, capfd):
    root = logging.getLogger()
    logging_before = list(root.handlers), root.level
    out = tmp_path / "data"
    rc, err = stderr_of(capfd, "generate", "--config", "smoke", "--out", str(out), *TINY,
                        cwd=tmp_path)
    assert rc == 0, err
    (line,) = [x for x in err.splitlines() if "generate:" in x]
    assert line.startswith("INFO scenecl.benchmark.runtime.progress: generate: 9/9 frame(s) in ")
    again = tmp_path / "again"
    rc, err = stderr_of(capfd, "generate", "--quiet", "--config", "smoke", "--out", str(again),
                        *TINY, cwd=tmp_path)
    assert rc == 0 and err == "", err
    assert (list(root.handlers), root.level) == logging_before  # put back by each command


def test_progress_rules(capsys, caplog):
    """Off a terminal (pytest's capture): a stage's loop logs one line, a loop inside a stage
    nothing; above INFO (--quiet) neither; the workers' TQDM_DISABLE silences it."""
    caplog.set_level(logging.INFO, "scenecl.benchmark.runtime.progress")
    assert list(Progress(range(3), desc="jobs", unit="job")) == [0, 1, 2]
    assert list(Progress(range(4), desc="epoch 1", leave=False)) == [0, 1, 2, 3]
    with Progress(total=5, desc="frames", unit="frame") as bar:
        bar.update(2)
    assert [r.getMessage().rsplit(" in ", 1)[0] for r in caplog.records] == \
        ["jobs: 3/3 job(s)", "frames: 2/5 frame(s)"]
    assert capsys.readouterr().err == ""
    caplog.clear()
    caplog.set_level(logging.WARNING, "scenecl.benchmark.runtime.progress")
    list(Progress(range(3), desc="jobs"))
    assert not caplog.records and capsys.readouterr().err == ""


def test_each_data_note_is_logged_once_per_sequence(smoke_cfg, caplog, monkeypatch):
    """A run splits each scene in three places (the data stage, pre-training's evaluation, the
    job's frames): the sequence's invalid poses are said once."""
    monkeypatch.setattr(scannet, "_said", set())  # what earlier tests made this process say
    caplog.set_level(logging.INFO, "scenecl.benchmark.data.scannet")
    for _ in range(3):
        for scene in smoke_cfg.data.scenes:
            adaptation_split(smoke_cfg, scene)
    notes = [r.getMessage() for r in caplog.records if "invalid pose" in r.getMessage()]
    sequences = {n.split(":")[0] for n in notes}
    assert notes and len(notes) == len(sequences), notes


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_subcommand_has_a_description_and_an_example(command, capsys):
    parser = build_parser()
    with pytest.raises(SystemExit):
        parser.parse_args([command, "--help"])
    text = capsys.readouterr().out
    usage, description = text.split("\n\n")[:2]
    assert usage.startswith(f"usage: scenecl {command}")
    assert not description.startswith(("positional", "options")), text
    assert f"examples:\n  scenecl {command} " in text
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    undocumented = [a.dest for a in sub.choices[command]._actions if not a.help]
    assert not undocumented, undocumented
