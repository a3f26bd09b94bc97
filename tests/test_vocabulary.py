"""One vocabulary on every command: old spellings still work, each with one line naming the new one."""
from __future__ import annotations

import subprocess
import sys

from uniada_sim.cli_options import DEPRECATED, canonical_argv
from uniada_sim.cli_parsers import build_parser


def test_old_spellings_are_rewritten_with_one_note_each():
    argv, notes = canonical_argv(["sweep", "--victims", "a,b", "--methods=uniada", "--out-dir", "x", "--victims", "c"])
    assert argv == ["sweep", "--victim", "a,b", "--conditions=uniada", "--out", "x", "--victim", "c"]
    assert notes == ["uniada-sim sweep: --victims is deprecated; use --victim",
                     "uniada-sim sweep: --methods is deprecated; use --conditions",
                     "uniada-sim sweep: --out-dir is deprecated; use --out"]
    # offline keeps --methods (the attacks of a command that drives nothing); drive's --eps is the noise
    assert canonical_argv(["offline", "--methods", "all"]) == (["offline", "--methods", "all"], [])
    assert canonical_argv(["drive", "--eps", "4"])[0] == ["drive", "--noise-eps", "4"]


def test_every_new_spelling_parses_and_the_old_ones_are_gone_from_the_parsers():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices
    for command, table in DEPRECATED.items():
        flags = {f for a in sub[command]._actions for f in a.option_strings}
        assert set(table.values()) <= flags, command
        assert not set(table) & flags, command          # an old spelling only through the rewrite


def test_the_top_level_help_is_complete():
    out = subprocess.run([sys.executable, "-m", "uniada_sim.cli", "--help"], capture_output=True, text=True).stdout
    assert "compare failure rates with intervals." in out and "--noise-eps" in out and "--out PATH" in out
    err = subprocess.run([sys.executable, "-m", "uniada_sim.cli", "drive", "--eps", "4", "--help"],
                         capture_output=True, text=True).stderr
    assert err.strip() == "uniada-sim drive: --eps is deprecated; use --noise-eps"


def test_a_bad_thread_count_is_one_line_before_any_work():
    import os

    out = subprocess.run([sys.executable, "-m", "uniada_sim.cli", "drive", "--victim", "highway-pilotnet",
                          "--episodes", "1"], capture_output=True, text=True,
                         env={**os.environ, "UNIADA_SIM_THREADS": "two"})
    assert out.returncode == 1 and out.stderr.strip() == (
        "uniada-sim: UNIADA_SIM_THREADS='two': expected an integer from 1 to 1024")
