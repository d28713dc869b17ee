"""`feudalnav demo` (the README's main job): refuses busy ports before building or starting anything."""

import socket

from services.cli import main


def test_demo_refuses_a_busy_port_naming_the_flag(tmp_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        code = main(["demo", "--data-dir", str(tmp_path), "--port", str(port)])
    assert code == 2
    err = capsys.readouterr().err
    assert f"--port {port} is in use" in err
    assert not (tmp_path / "houses").exists()  # nothing was built
