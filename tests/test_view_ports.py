"""Issue 29 item 9: ``fgcal view --port P`` fixes both ports the served viewer uses (the web page on P, the
recording's gRPC on P + 1) and prints the address and the SSH tunnel that reaches it."""

import subprocess

import pytest

from factorgraph_cal.cli.main import main
from factorgraph_cal.inspection import viz


class _FakeServer:
    started = []

    def __init__(self, cmd, **kw):
        _FakeServer.started.append(cmd)

    def wait(self):
        return 0


@pytest.fixture
def rrd(tmp_path, monkeypatch):
    path = tmp_path / "session.rrd"
    path.write_bytes(b"RRF2" + b"\0" * 12)  # the magic is what fgcal view checks before serving
    monkeypatch.setattr(viz, "has_display", lambda: False)
    monkeypatch.setattr(viz.subprocess, "Popen", _FakeServer)
    _FakeServer.started.clear()
    return path


def test_port_fixes_both_ports_and_prints_the_tunnel(rrd, capsys):
    assert main(["view", str(rrd), "--port", "9876"]) == 0
    (cmd,) = _FakeServer.started
    assert cmd[cmd.index("--web-viewer-port") + 1] == "9876" and cmd[cmd.index("--port") + 1] == "9877"
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1"
    out = capsys.readouterr().out
    assert "open http://127.0.0.1:9876/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9877%2Fproxy" in out
    assert "ssh -L 9876:127.0.0.1:9876 -L 9877:127.0.0.1:9877 THIS_HOST" in out


def test_without_port_two_free_ones(rrd):
    assert main(["view", str(rrd)]) == 0
    (cmd,) = _FakeServer.started
    web, grpc = int(cmd[cmd.index("--web-viewer-port") + 1]), int(cmd[cmd.index("--port") + 1])
    assert 0 < web < 65536 and 0 < grpc < 65536 and web != grpc


def test_the_port_range_leaves_room_for_grpc(rrd, capsys):
    with pytest.raises(SystemExit) as e:
        main(["view", str(rrd), "--port", "65535"])
    assert e.value.code == 2 and "≤ 65534" in capsys.readouterr().err


def test_the_rerun_cli_has_the_options_fgcal_passes():
    """The flags serve_command gives are the installed rerun CLI's."""
    text = subprocess.run(viz.rerun_command() + ["--help"], capture_output=True, text=True, timeout=60).stdout
    for flag in ("--serve-web", "--bind", "--web-viewer-port", "--port"):
        assert f"{flag} " in text or f"{flag}\n" in text, flag
