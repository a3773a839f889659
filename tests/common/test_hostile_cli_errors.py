"""The shared end of every command: a message and an exit code, the traceback only on request."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

from come_distill.common.errors import DEBUG_ENV, INTERRUPTED, run_command


def fails(error: BaseException):
    def body(argv):
        raise error
    return body


def test_expected_errors_are_two_lines_and_code_2(capsys):
    assert run_command("prog", fails(ValueError("bad value; do this")), []) == 2
    assert capsys.readouterr().err.splitlines() == [
        "prog: error: bad value; do this", f"(prog: run with --debug or {DEBUG_ENV}=1 to see the traceback)"]
    assert run_command("prog", fails(KeyError("unknown name 'x'")), [], expected=(KeyError,)) == 2
    assert "prog: error: unknown name 'x'\n" in capsys.readouterr().err  # without KeyError's extra quotes


def test_debug_flag_or_environment_shows_the_traceback_and_the_flag_is_not_passed_on(monkeypatch):
    seen = []
    assert run_command("prog", lambda argv: seen.append(argv) or 0, ["a", "--debug", "b"]) == 0
    assert seen == [["a", "b"]]
    with pytest.raises(ValueError):
        run_command("prog", fails(ValueError("x")), ["--debug"])
    monkeypatch.setenv(DEBUG_ENV, "1")
    with pytest.raises(ValueError):
        run_command("prog", fails(ValueError("x")), [])
    monkeypatch.setenv(DEBUG_ENV, "0")
    assert run_command("prog", fails(ValueError("x")), []) == 2


def test_bugs_keep_their_traceback_and_ctrl_c_is_one_line(capsys):
    with pytest.raises(TypeError):
        run_command("prog", fails(TypeError("a bug")), [])
    assert run_command("prog", fails(KeyboardInterrupt()), []) == INTERRUPTED == 130
    assert capsys.readouterr().err == "prog: interrupted\n"


WARNS = """
import sys, warnings
from come_distill.common.errors import run_command
def body(argv):
    warnings.warn("the predictor records no teacher")
    warnings.warn("--p is deprecated: write --ratios", FutureWarning)
    warnings.warn("a library's own", RuntimeWarning)
raise SystemExit(run_command("prog", body, sys.argv[1:]))
"""


@pytest.mark.parametrize("debug", [False, True])
def test_warnings_are_one_line_named_after_the_command_and_python_s_on_debug(debug):
    shown = subprocess.run([sys.executable, "-c", WARNS, *(["--debug"] if debug else [])], capture_output=True,
                           text=True, check=True).stderr.splitlines()
    if not debug:
        assert shown == ["prog: warning: the predictor records no teacher",
                         "prog: warning: --p is deprecated: write --ratios",
                         "prog: warning: RuntimeWarning: a library's own"]
    else:  # Python's own format: where it was raised, and the source line
        assert shown[0] == "<string>:5: UserWarning: the predictor records no teacher" and len(shown) == 3


COMMANDS = {
    "come-cache": ("come_distill.cache.cli", ["--no-such-flag"]),
    "come-export": ("come_distill.export.cli", ["p.safetensors", "--out", "o", "--format", "tflite"]),
    "come-accelerate": ("come_distill.accelerate.cli", ["--no-such-flag"]),
    "come-masks": ("come_distill.evaluation.masks_cli", ["--no-such-flag"]),
    "come-quickstart": ("come_distill.demo.quickstart", ["--envs", "0"]),
    "come-sweep": ("come_distill.sweep.cli", ["--seeds", "x"]),
}


@pytest.mark.parametrize("prog", list(COMMANDS))
def test_a_bad_flag_is_two_lines_without_the_usage_block(prog, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    module, argv = COMMANDS[prog]
    assert importlib.import_module(module).main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith(f"{prog}: error: ") and "usage:" not in lines[0], lines
    assert lines[0].endswith(f"({prog} --help lists the flags)") and not list(tmp_path.iterdir())
