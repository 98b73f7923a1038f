"""The transcripts in docs/ are what the commands print (tools/transcripts.py).

Each transcript is run again for real and compared with the docs up to what changes
from run to run (times, hashes, tokens, temporary paths, ports, round-off-level numbers:
``transcripts.normalise``). After a change of what a command prints, regenerate them with
``python tools/transcripts.py`` and review the diff.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
import transcripts  # tools/ is not a package: on sys.path above


@pytest.mark.slow
@pytest.mark.parametrize("name", list(transcripts.TRANSCRIPTS))
def test_docs_transcript_is_what_the_commands_print(name: str) -> None:
    generate = transcripts.TRANSCRIPTS[name][1]
    assert transcripts.normalise(transcripts.in_docs(name)) == transcripts.normalise(generate())


def test_every_transcript_has_its_block_in_the_docs() -> None:
    for name in transcripts.TRANSCRIPTS:
        text = transcripts.in_docs(name)
        assert text.startswith("$ parcal "), (name, text[:80])


def test_normalise_keeps_what_a_run_decides() -> None:
    a = "deployment 1: v2 deployed; active model 1740f5ea3862 (55 poses, 71.7 s) 0:00:04 1.7e-11"
    b = "deployment 1: v2 deployed; active model 0123456789ab (55 poses, 8.2 s) 0:01:00  3e-12"
    assert transcripts.normalise(a) == transcripts.normalise(b)
    for other in (
        a.replace("v2", "v3"),
        a.replace("55 poses", "54 poses"),
        a.replace("deployed", "failed"),
        a.replace("1.7e-11", "1.7e-3"),  # a real error, not round-off
    ):
        assert transcripts.normalise(other) != transcripts.normalise(a), other
    # a full bar's count is how many iterations reached round-off; a partial one is kept
    full, part = "job 1 succeeded ━━━ 7/7", "job 1 failed ━━ 3/7"
    assert transcripts.normalise(full) == transcripts.normalise("job 1 succeeded ━━━ 5/5")
    assert transcripts.normalise(part) != transcripts.normalise("job 1 failed ━━ 3/5")


def test_check_reports_a_stale_transcript(monkeypatch: pytest.MonkeyPatch) -> None:
    name = "offline"
    page, _ = transcripts.TRANSCRIPTS[name]
    stale = transcripts.in_docs(name).replace("36.84", "51.52")
    monkeypatch.setitem(transcripts.TRANSCRIPTS, name, (page, lambda: stale))
    assert transcripts.main(["--check", name]) == 1
    fresh = transcripts.in_docs(name)
    monkeypatch.setitem(transcripts.TRANSCRIPTS, name, (page, lambda: fresh))
    assert transcripts.main(["--check", name]) == 0
