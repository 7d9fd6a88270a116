"""The tests' CPU budget tool (tests/heavy.py): the log report flags a test using more cores than
its tokens claim, and the per-second load adds up the tests that overlap."""

from __future__ import annotations

import json
import os

from heavy import TOKENS_PER_CORE, report


def test_report_flags_a_test_over_its_tokens_and_sums_overlapping_load(tmp_path):
    log = tmp_path / "cpu.jsonl"
    rows = [  # a 10 s test using 2 cores on 1 core's tokens, and a light one within its tokens beside it
        {"test": "t::heavy", "tokens": TOKENS_PER_CORE, "start": 100.0, "end": 110.0, "cpu_s": 20.0, "worker": "gw0"},
        {"test": "t::light", "tokens": 1, "start": 100.0, "end": 110.0, "cpu_s": 2.0, "worker": "gw1"},
    ]
    log.write_text("".join(json.dumps(r) + "\n" for r in rows))
    text = report(str(log))
    assert text.splitlines()[1].startswith("t::heavy") and " 2.00 " in text.splitlines()[1]
    assert "1 test(s) longer than 2 s used over 1.25x" in text
    assert "22 CPU-s in the tests" in text
    busy = int(text.rsplit("; ", 1)[1].split(" s with")[0])
    assert busy == (10 if (os.cpu_count() or 2) < 2.2 else 0)  # 2.2 cores asked for 10 s
