"""``sonar-mast3r checkpoint convert|fetch`` (fetch offline: the network is mocked/unreachable)."""

from __future__ import annotations

import argparse
import json
import socket
import urllib.error
from pathlib import Path

import pytest
import torch
import typer
from safetensors.torch import load_file
from typer.testing import CliRunner

from sonar_mast3r.cli import checkpoint as cli_checkpoint
from sonar_mast3r.errors import CheckpointError, ConfigError
from sonar_mast3r.models.mast3r import read_checkpoint
from sonar_mast3r.models.mast3r.fetch import download_checkpoint

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture
def app() -> typer.Typer:
    app = typer.Typer()

    @app.callback()
    def _root() -> None:
        """Test root."""

    cli_checkpoint.register(app)
    return app


def test_fetch_offline_fails_cleanly(app, tmp_path, monkeypatch):
    def offline(*_a, **_k):
        raise urllib.error.URLError(socket.gaierror(-3, "Temporary failure in name resolution"))

    monkeypatch.setattr("urllib.request.urlopen", offline)
    out = tmp_path / "w.pth"
    res = CliRunner().invoke(app, ["checkpoint", "fetch", "--accept-licence", "-o", str(out)])
    assert isinstance(res.exception, CheckpointError)
    msg = str(res.exception)
    assert "offline" in msg and "name resolution" in msg and "curl" in msg
    assert "CC BY-NC-SA 4.0" in " ".join(
        res.output.split()
    )  # the licence is shown before any download
    assert not out.exists() and not list(tmp_path.iterdir())


def test_download_unreachable_server_is_checkpoint_error(tmp_path):
    # Port 9 on localhost refuses the connection: a real, instant network failure.
    with pytest.raises(CheckpointError, match="offline"):
        download_checkpoint(tmp_path / "x.pth", url="http://127.0.0.1:9/x.pth", timeout=2)
    assert not list(tmp_path.iterdir())
    (tmp_path / "afile").write_text("")  # a destination that cannot exist is not "offline"
    with pytest.raises(CheckpointError, match="cannot write"):
        download_checkpoint(tmp_path / "afile" / "x.pth", url="http://127.0.0.1:9/x.pth")
    with pytest.raises(CheckpointError, match="is a folder"):  # before any download
        download_checkpoint(tmp_path, url="http://127.0.0.1:9/x.pth")
    for url in ("notaurl", "example.com/x.pth"):  # no scheme: a CheckpointError, no traceback
        with pytest.raises(CheckpointError, match="not a download address"):
            download_checkpoint(tmp_path / "x.pth", url=url)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_convert_to_a_folder_is_refused(tmp_path):
    from sonar_mast3r.models.mast3r.checkpoint import convert_checkpoint

    src = tmp_path / "in.pth"
    torch.save({"model": {"a": torch.zeros(2)}}, src)
    (tmp_path / "out").mkdir()
    with pytest.raises(CheckpointError, match="is a folder"):
        convert_checkpoint(src, tmp_path / "out")


def test_fetch_requires_licence_acceptance(app, tmp_path):
    res = CliRunner().invoke(app, ["checkpoint", "fetch", "-o", str(tmp_path / "w.pth")])
    assert isinstance(res.exception, ConfigError)
    assert "licence" in str(res.exception)


def test_convert_command(app, tmp_path, shared_dir: Path):
    root = shared_dir / "fixtures" / "mast3r_tiny"
    if not root.is_dir():
        pytest.skip("mast3r_tiny fixture not available")
    sd = load_file(root / "model.safetensors")
    src = tmp_path / "tiny.pth"
    torch.save({"model": sd, "args": argparse.Namespace(model="AsymmetricMASt3R()")}, src)
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps(json.loads((root / "config.json").read_text())))
    dst = tmp_path / "tiny.safetensors"
    res = CliRunner().invoke(
        app, ["checkpoint", "convert", str(src), str(dst), "--config", str(cfg)]
    )
    assert res.exit_code == 0, res.output
    assert len(read_checkpoint(dst).state_dict) == 669
    # Without --config the tiny weights do not fit the official architecture: clear error.
    res = CliRunner().invoke(app, ["checkpoint", "convert", str(src), str(tmp_path / "o.st")])
    assert isinstance(res.exception, CheckpointError)
    assert "missing" in str(res.exception) or "shape" in str(res.exception)
    assert not (tmp_path / "o.st").exists()


def test_download_is_verified_before_it_is_put_in_place(tmp_path):
    """A file that fails the check never appears at the destination."""
    import http.server
    import threading

    (tmp_path / "srv").mkdir()
    (tmp_path / "srv" / "w.pth").write_bytes(b"not a checkpoint")

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def __init__(self, *a, **k):
            super().__init__(*a, directory=str(tmp_path / "srv"), **k)

        def log_message(self, *a):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Quiet)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}/w.pth"
    try:

        def refuse(path):
            raise CheckpointError(f"{path}: bad")

        with pytest.raises(CheckpointError, match="bad"):
            download_checkpoint(tmp_path / "out" / "w.pth", url=url, timeout=5, verify=refuse)
        assert not list((tmp_path / "out").iterdir())  # no file, no temporary left
        seen = []
        got = download_checkpoint(
            tmp_path / "out" / "w.pth", url=url, timeout=5, verify=seen.append
        )
        assert got.read_bytes() == b"not a checkpoint" and seen and not seen[0].exists()
    finally:
        server.shutdown()


def test_fetch_url_and_timeout(app, tmp_path, monkeypatch):
    """--url is where the file comes from, --timeout bounds the wait for a silent server.
    Loopback only: an ignored --url would go to a refused local port, not the internet."""
    import contextlib
    import http.server
    import threading
    import time

    from sonar_mast3r.models.mast3r import fetch as fetch_mod

    monkeypatch.setattr(fetch_mod, "OFFICIAL_URL", "http://127.0.0.1:9/official.pth")
    checked = []

    def fake_verify(path, name):  # the official architecture check needs the real weights
        checked.append(Path(path).read_bytes())
        return 7

    monkeypatch.setattr(cli_checkpoint, "_verify", fake_verify)
    payload = b"weights from the loopback server"

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            if self.path == "/slow.pth":
                time.sleep(3.0)  # longer than --timeout, far shorter than the default 30 s
            self.send_response(200)
            self.send_header("Content-Length", str(len(payload)))
            self.end_headers()
            with contextlib.suppress(OSError):  # the client may have given up
                self.wfile.write(payload)

        def log_message(self, *a):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    server.handle_error = lambda *a: None
    threading.Thread(target=server.serve_forever, daemon=True).start()
    base = f"http://127.0.0.1:{server.server_address[1]}"
    try:
        out = tmp_path / "w.pth"
        args = ["checkpoint", "fetch", "--accept-licence", "-o", str(out)]
        res = CliRunner().invoke(app, [*args, "--url", f"{base}/w.pth", "--timeout", "5"])
        assert res.exit_code == 0, f"{res.output}\n{res.exception!r}"
        assert out.read_bytes() == payload and checked == [payload]
        assert "7 tensors" in res.output

        slow = tmp_path / "slow.pth"
        args = ["checkpoint", "fetch", "--accept-licence", "-o", str(slow)]
        t0 = time.monotonic()
        res = CliRunner().invoke(app, [*args, "--url", f"{base}/slow.pth", "--timeout", "0.5"])
        elapsed = time.monotonic() - t0
        assert isinstance(res.exception, CheckpointError), res.output
        assert f"{base}/slow.pth" in str(res.exception)
        assert elapsed < 2.5  # gave up after --timeout, before the server answered
        assert not slow.exists() and len(checked) == 1

        res = CliRunner().invoke(app, [*args, "--url", f"{base}/w.pth", "--timeout", "0"])
        assert isinstance(res.exception, ConfigError) and "--timeout" in str(res.exception)
    finally:
        server.shutdown()
        server.server_close()
