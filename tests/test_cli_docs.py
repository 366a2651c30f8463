"""docs/cli.md shows each verb's help exactly as `cosim VERB --help` prints it (80 columns)."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from cosim.cli import main

DOC = Path(__file__).resolve().parents[1] / "docs" / "cli.md"
VERBS = ["", "build-fmus", "info", "simulate", "run", "sweep", "plot"]


def documented(verb: str) -> str:
    """The ```text block under the heading '## `cosim VERB`' of docs/cli.md."""
    heading = f"## `cosim{' ' + verb if verb else ''}`"
    match = re.search(re.escape(heading) + r"\n\n```text\n(.*?)\n```", DOC.read_text(encoding="utf-8"), re.S)
    assert match, f"docs/cli.md has no help block under {heading}"
    return match.group(1)


@pytest.mark.parametrize("verb", VERBS)
def test_docs_show_the_help_of(verb: str, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "80")
    with pytest.raises(SystemExit) as done:
        main([verb, "--help"] if verb else ["--help"])
    assert done.value.code == 0
    assert capsys.readouterr().out.rstrip("\n") == documented(verb)
