"""fetch_data against a local HTTP mirror on 127.0.0.1: hashes checked, a corrupted file refused, no network named."""

from __future__ import annotations

import functools
import hashlib
import http.server
import json
import re
import shutil
import socket
import threading
from pathlib import Path

import pytest

from experiments import fetch_data
from mcia.data import fetch as F

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture
def mirror(tmp_path):
    """A folder served over HTTP on 127.0.0.1 (a free port) for the test's duration -> (root, url)."""
    root = tmp_path / "mirror"
    root.mkdir()
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(root))
    handler.log_message = lambda *a: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    server.timeout = 5
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    try:
        yield root, f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)


def entry_for(path: str, content: bytes) -> F.Entry:
    return F.Entry(hashlib.sha256(content).hexdigest(), path, len(content))


def test_registry_matches_the_shipped_models():
    entries = F.read_registry()
    assert len(entries) == 26 + 2 + 282 and {e.dataset for e in entries} == set(F.SOURCES)
    for model in ("salsa", "fighting"):
        text = (Path(F.__file__).parents[1] / "assets" / model / "TRAINING.md").read_text()
        trained = dict((p, h) for h, p in re.findall(r"^\s+([0-9a-f]{64})\s+(\S+)\s*$", text, re.M))
        assert trained, model
        registered = {e.path.split("/", 1)[1]: e.sha256 for e in entries}
        assert all(registered[p] == h for p, h in trained.items()), model
    salsa = [e for e in entries if e.dataset == "cmu_duets"]
    assert F.source_url(salsa[0]).startswith("https://raw.githubusercontent.com/beemsoft/")
    assert F.source_url(salsa[0], "http://m/") == f"http://m/{salsa[0].path}"


def test_malformed_registry_line_is_named(tmp_path):
    bad = tmp_path / "registry.txt"
    bad.write_text("# comment\nabc cmu_duets/x.bvh 3\n")
    with pytest.raises(ValueError, match=r"registry.txt:2: expected 'sha256 path size'"):
        F.read_registry(bad)


def test_fetch_checks_hashes_and_refuses_a_corrupted_file(mirror, tmp_path):
    root, url = mirror
    good, corrupt = b"HIERARCHY\nROOT hip\n" * 50, b"frame 1 2 3\n" * 40
    (root / "cmu_duets").mkdir()
    (root / "cmu_duets" / "60_01_scaled.bvh").write_bytes(good)
    (root / "cmu_duets" / "61_01_scaled.bvh").write_bytes(corrupt[:-1] + b"X")  # one byte off
    registry = [entry_for("cmu_duets/60_01_scaled.bvh", good), entry_for("cmu_duets/61_01_scaled.bvh", corrupt)]
    dest = tmp_path / "data"
    summary = F.fetch(("cmu_duets",), dest, url, registry=registry)
    assert summary["fetched"] == 1 and len(summary["failed"]) == 1
    assert "61_01_scaled.bvh: SHA-256 mismatch" in summary["failed"][0] and url in summary["failed"][0]
    assert F.sha256_file(dest / "cmu_duets" / "60_01_scaled.bvh") == registry[0].sha256
    assert not (dest / "cmu_duets" / "61_01_scaled.bvh").exists()
    assert not list(dest.rglob("*.part"))
    again = F.fetch(("cmu_duets",), dest, url, registry=registry[:1])
    assert (again["fetched"], again["present"]) == (0, 1)
    (dest / "cmu_duets" / "60_01_scaled.bvh").write_bytes(b"damaged")  # a damaged local copy is replaced
    assert F.fetch(("cmu_duets",), dest, url, registry=registry[:1])["fetched"] == 1


def test_missing_file_and_no_network_are_named(mirror, tmp_path):
    _, url = mirror
    registry = [entry_for("cmu_interactions/18_01.bvh", b"a"), entry_for("cmu_interactions/19_01.bvh", b"b")]
    summary = F.fetch(("cmu_interactions",), tmp_path / "d", url, registry=registry)
    assert len(summary["failed"]) == 2 and "HTTP 404" in summary["failed"][0]
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        closed = f"http://127.0.0.1:{s.getsockname()[1]}"
    summary = F.fetch(("cmu_interactions",), tmp_path / "d", closed, registry=registry)
    assert len(summary["failed"]) == 1 and summary["not_tried"] == 1
    assert "cannot reach" in summary["failed"][0] and F.URL_ENV in summary["failed"][0]
    with pytest.raises(ValueError, match="unknown dataset"):
        F.fetch(("boxing",), tmp_path / "d", url, registry=registry)


def test_data_dir_from_the_environment_not_the_working_directory(monkeypatch, tmp_path):
    monkeypatch.setenv(F.DATA_ENV, str(tmp_path / "elsewhere"))
    monkeypatch.chdir(tmp_path)
    assert F.data_dir() == tmp_path / "elsewhere"
    monkeypatch.delenv(F.DATA_ENV)
    assert F.data_dir().is_absolute()


@pytest.mark.skipif(not (DATA / "cmu_interactions").is_dir(), reason="../shared/data/cmu_interactions not present")
def test_command_fetches_real_files_from_the_mirror(mirror, tmp_path, monkeypatch, capsys):
    """The real handshake pair served locally: the command's files hash to the registry; then one corrupted."""
    root, url = mirror
    shutil.copytree(DATA / "cmu_interactions", root / "cmu_interactions")
    dest = tmp_path / "data"
    monkeypatch.setenv(F.URL_ENV, url)
    summary = fetch_data.main(["--datasets", "cmu_interactions", "--dest", str(dest)])
    assert summary["fetched"] == 2 and not summary["failed"]
    registry = {e.path: e.sha256 for e in F.read_registry()}
    for name in ("18_01.bvh", "19_01.bvh"):
        assert F.sha256_file(dest / "cmu_interactions" / name) == registry[f"cmu_interactions/{name}"]
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["fetched"] == 2
    corrupted = root / "cmu_interactions" / "19_01.bvh"
    corrupted.write_bytes(corrupted.read_bytes().replace(b"0", b"1", 1))
    (dest / "cmu_interactions" / "19_01.bvh").unlink()
    with pytest.raises(SystemExit) as stop:
        fetch_data.main(["--datasets", "cmu_interactions", "--dest", str(dest)])
    assert stop.value.code == 1
    assert "19_01.bvh: SHA-256 mismatch" in capsys.readouterr().err


def test_commands_default_to_the_data_folder(monkeypatch):
    from mcia.data.dataset import DatasetConfig

    monkeypatch.delenv(F.DATA_ENV, raising=False)
    assert DatasetConfig().bvh_dir == str(F.data_dir() / "cmu_duets")
    assert Path(DatasetConfig().bvh_dir).is_absolute()
