"""The CLI's error contract: one line and exit status 2 for bad input, ``--debug`` for the full
traceback, and an interrupt message that says what the interrupted command left on disk."""

from __future__ import annotations

import pytest

from torchrl_core import cli
from torchrl_core.data import DatasetFormatError


def test_debug_raises_the_error_with_its_traceback(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert cli.main(["info", str(tmp_path / "empty")]) == 2
    line = capsys.readouterr().err.strip()
    assert line.startswith("torchrl-core info: error: ") and "\n" not in line
    with pytest.raises(DatasetFormatError, match="empty"):
        cli.main(["--debug", "info", str(tmp_path / "empty")])


@pytest.mark.parametrize(
    "argv, left",
    [
        (["study", "--config", "quickstart"], "the finished cells are kept"),
        (["train-policy"], "OUT/checkpoint.pt) is intact; --resume continues"),
        (["generate"], "no partial one is left; --resume generates the rest"),
        (["tasks"], "nothing was written"),
    ],
)
def test_an_interrupt_says_what_the_command_left(argv, left, monkeypatch, capsys):
    def interrupted(args):
        raise KeyboardInterrupt

    name = "_cmd_" + argv[0].replace("-", "_")
    monkeypatch.setattr(cli, name, interrupted)
    assert cli.main(argv) == 130
    err = capsys.readouterr().err
    assert err.startswith(f"torchrl-core {argv[0]}: interrupted; ") and left in err
    with pytest.raises(KeyboardInterrupt):
        cli.main(["--debug", *argv])
