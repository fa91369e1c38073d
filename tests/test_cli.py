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
