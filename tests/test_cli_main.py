"""``facefit.cli.main(argv)``: the command line run in-process, returning its exit status."""

from __future__ import annotations

from importlib.metadata import version

from facefit.cli import main


def error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("error:")]


def test_main_returns_zero_and_prints_the_command_output(capsys):
    assert main(["models"]) == 0
    captured = capsys.readouterr()
    assert "default" in captured.out and "4284" in captured.out  # the default model's row
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"facefit {version('facefit')}"


def test_a_bad_file_returns_one_with_one_error_line(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a model")
    assert main(["info", str(bad)]) == 1
    captured = capsys.readouterr()
    lines = error_lines(captured.err)
    assert len(lines) == 1 and str(bad) in lines[0] and "unknown model format" in lines[0]
    assert "Traceback" not in captured.err + captured.out
    # the interpreter is still running: a second call works, and a missing file is also one line
    assert main(["info", str(tmp_path / "missing.npz")]) == 1
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "missing.npz" in lines[0] and "no such file" in lines[0]


def test_usage_errors_return_two_with_click_usage_text(capsys):
    assert main(["no-such-command"]) == 2
    err = capsys.readouterr().err
    assert "Usage: facefit" in err and "No such command 'no-such-command'" in err
    assert main([]) == 2  # no arguments: the help on stderr, as ``facefit`` alone prints it
    assert "Commands:" in capsys.readouterr().err
