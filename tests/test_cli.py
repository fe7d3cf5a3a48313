"""The ``corepp`` dispatcher: the usage needs no command module, and every command reaches its own parser."""

from __future__ import annotations

import subprocess
import sys

import pytest

from corepp.cli import COMMANDS, main
from corepp.cli.commands import HANDLERS


def test_the_usage_and_the_handlers_name_the_same_commands():
    assert list(HANDLERS) == list(COMMANDS)


def test_help_imports_no_command_module(tmp_path):
    # `corepp --help` must stay instant: a fresh interpreter prints the usage without torch or any command.
    code = ("import sys; from corepp.cli import main; rc = main(['--help']); "
            "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith(('corepp.cli.', 'corepp.train'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=tmp_path).stdout
    *usage, loaded = out.strip().splitlines()
    assert loaded == "[]"
    for name, help_ in COMMANDS.items():
        assert any(line.split()[:1] == [name] and help_ in line for line in usage), name


def test_unknown_command_exits_2_with_the_usage(capsys):
    assert main(["no-such-command"]) == 2
    err = capsys.readouterr().err
    assert "unknown command 'no-such-command'" in err and "fit-volume-head" in err


@pytest.mark.parametrize("name", list(COMMANDS))
def test_each_command_reaches_its_own_parser(name, capsys):
    with pytest.raises(SystemExit) as done:
        main([name, "--help"])
    assert done.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: corepp {name} ")
