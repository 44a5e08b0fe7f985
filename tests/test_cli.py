from bridge.cli import main


def test_help_lists_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for cmd in ("sim", "run", "world", "bench", "natnet-relay"):
        assert cmd in out


def test_unknown_command_is_usage_error(capsys):
    assert main(["fly-to-the-moon"]) == 2
    assert "unknown command" in capsys.readouterr().err
