"""The command line: every subcommand explains itself with an example."""

import argparse

import pytest

from service.cli import build_parser, main


def _leaf_commands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield prefix
        return
    for name, child in subs[0].choices.items():
        yield from _leaf_commands(child, (*prefix, name))


LEAVES = list(_leaf_commands(build_parser()))


def test_the_documented_commands_exist() -> None:
    names = {leaf[0] for leaf in LEAVES}
    assert {"synth", "data"} <= names
    assert ("data", "inspect") in LEAVES


@pytest.mark.parametrize("leaf", LEAVES, ids=[" ".join(leaf) for leaf in LEAVES])
def test_help_says_what_it_does_with_an_example(
    leaf: tuple[str, ...], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as stop:
        main([*leaf, "--help"])
    assert stop.value.code == 0
    text = capsys.readouterr().out
    assert "example" in text.lower()
    assert f"hybrid-predict {' '.join(leaf)}" in text


def test_no_subcommand_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as stop:
        main([])
    assert stop.value.code == 2


def test_bench_io_reads_a_file_back_and_logs_to_rerun(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "io", "--rows", "3000", "--repeats", "1", "--frames", "5"]) == 0
    out = capsys.readouterr().out
    assert "INTERACTION file of 3000 rows" in out and "ms per frame of 50 agents" in out


def test_serve_refuses_outputs_it_cannot_keep_before_loading_anything(
    tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    """One file for both outputs, or a folder as one, is refused before any
    model is loaded (the models folder named does not exist and is not made),
    and serve leaves the signals' handlers as it found them."""
    import signal

    models = tmp_path / "models"
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    same = tmp_path / "out.bin"
    assert main(["serve", "--models", str(models), "--rerun-save", str(same),
                 "--decision-log", str(same)]) == 2  # fmt: skip
    assert "are the same file" in capsys.readouterr().err
    folder = tmp_path / "logs"
    folder.mkdir()
    assert main(["serve", "--models", str(models), "--decision-log", str(folder)]) == 2
    assert "--decision-log" in (err := capsys.readouterr().err) and "is a folder" in err
    assert not models.exists() and not list(folder.iterdir())
    assert {sig: signal.getsignal(sig) for sig in handlers} == handlers


def test_serve_says_when_it_will_replace_an_output(
    tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    from service.commands.serve import _check_outputs

    old = tmp_path / "decisions.msgpack"
    old.write_bytes(b"a complete log of the last run")
    _check_outputs(argparse.Namespace(rerun_save=None, decision_log=old))
    assert f"--decision-log {old} exists: this run replaces it" in capsys.readouterr().err


def test_a_signal_while_serve_starts_asks_it_to_stop(capsys: pytest.CaptureFixture[str]) -> None:
    """SIGTERM (or SIGINT) during start-up sets the stop request instead of
    interrupting a load half-way; serve stops once started (service.daemon
    run_until_signal takes the same request)."""
    import os
    import signal

    from service.commands.serve import _stop_requests

    asked, original = _stop_requests()
    try:
        assert not asked.is_set()
        os.kill(os.getpid(), signal.SIGTERM)
        assert asked.wait(5.0)
    finally:
        for sig, handler in original.items():
            signal.signal(sig, handler)
    assert "SIGTERM while starting: stopping once started" in capsys.readouterr().err
