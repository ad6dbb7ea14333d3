"""The data resolver and ``companion data``: fetch over a real HTTP server on 127.0.0.1 (checked,
resumed, refused), --from copies, list, the resolver's order and its one-line error."""

from __future__ import annotations

import hashlib
import http.server
import re
import threading
from pathlib import Path

import pytest

from companion import datasets
from companion.cli import main
from companion.commands.data import list_text
from companion.errors import DataError
from tests.conftest import need_set

ORIGIN = "https://raw.githubusercontent.com/"
REPO = "someone/data/0123456789abcdef0123456789abcdef01234567"


class _Handler(http.server.BaseHTTPRequestHandler):
    """Files under the server's ``root``; honours ``Range: bytes=N-`` unless ``honour_range`` is off,
    and records every request's Range header."""

    def do_GET(self):
        srv = self.server
        rng = self.headers.get("Range")
        srv.requests.append((self.path, rng))
        path = srv.root / self.path.lstrip("/")
        if not path.is_file():
            self.send_error(404)
            return
        data = path.read_bytes()
        m = re.match(r"bytes=(\d+)-$", rng or "")
        if m and srv.honour_range:
            start = int(m.group(1))
            body = data[start:]
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        else:
            body = data
            self.send_response(200)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


@pytest.fixture
def server(tmp_path):
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    srv.root, srv.requests, srv.honour_range = tmp_path / "served", [], True
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    srv.url = f"http://127.0.0.1:{srv.server_address[1]}/"
    yield srv
    srv.shutdown()
    srv.server_close()


def _files() -> dict[str, bytes]:
    blob = bytes((i * 7919 + i // 251) % 256 for i in range(300_000))   # larger than one read chunk
    return {"scene/im0.png": blob, "scene/calib.txt": b"cam0=[1 0 0; 0 1 0; 0 0 1]\nbaseline=100\n",
            "LICENSE.txt": b"a licence text\n"}


def _manifest(served: Path, files: dict[str, bytes], upstream: dict[str, str] | None = None) -> dict:
    """A two-set manifest whose origins are ``ORIGIN + REPO/<path>``, the files served under ``served``
    at those paths; LICENSE.txt is an optional copy."""
    upstream = upstream or {}
    entries = []
    for rel, data in files.items():
        target = served / REPO / upstream.get(rel, rel)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)
        e = {"path": rel, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest(),
             "url": f"{ORIGIN}{REPO}/{upstream.get(rel, rel)}"}
        if rel == "LICENSE.txt":
            e["optional"] = True
        entries.append(e)
    other = {"path": "x.npy", "bytes": 3, "sha256": hashlib.sha256(b"abc").hexdigest(), "url": f"{ORIGIN}{REPO}/x.npy"}
    return {"format": 1, "origin": ORIGIN, "sets": {"tiny": {"files": entries}, "other": {"files": [other]}}}


def _fetch(server, root, manifest, **kw):
    return datasets.fetch_set("tiny", root, manifest, mirror=server.url, quiet=True, **kw)


def test_download_checks_and_puts_every_file_in_place_then_keeps_them(server, tmp_path):
    files = _files()
    m = _manifest(server.root, files, upstream={"scene/im0.png": "input/trainingQ/scene/im0.png"})
    r = _fetch(server, tmp_path / "data", m)
    assert (r["fetched"], r["kept"], r["warnings"]) == (3, 0, [])
    for rel, data in files.items():
        assert (tmp_path / "data" / "tiny" / rel).read_bytes() == data
    assert [p for p, _ in server.requests if "trainingQ" in p] == [f"/{REPO}/input/trainingQ/scene/im0.png"]
    assert not list((tmp_path / "data").rglob("*.part"))
    assert datasets.find_set("tiny", tmp_path / "data", m) == tmp_path / "data" / "tiny"
    n = len(server.requests)
    again = _fetch(server, tmp_path / "data", m)
    assert (again["fetched"], again["kept"]) == (0, 3) and len(server.requests) == n   # nothing asked twice


def test_the_mirror_comes_from_the_environment(server, tmp_path, monkeypatch):
    m = _manifest(server.root, _files())
    monkeypatch.setenv("COMPANION_DATA_MIRROR", server.url)
    datasets.fetch_set("tiny", tmp_path / "data", m, quiet=True)
    assert len(server.requests) == 3 and datasets.available("tiny", tmp_path / "data", m)


def test_a_checksum_mismatch_is_refused_and_nothing_is_left(server, tmp_path):
    files = _files()
    m = _manifest(server.root, files)
    (server.root / REPO / "scene" / "im0.png").write_bytes(files["scene/im0.png"][:-1] + b"X")   # tampered
    entry = next(e for e in m["sets"]["tiny"]["files"] if e["path"] == "scene/im0.png")
    got = hashlib.sha256(files["scene/im0.png"][:-1] + b"X").hexdigest()
    with pytest.raises(DataError) as err:
        _fetch(server, tmp_path / "data", m)
    msg = str(err.value)
    assert "tiny/scene/im0.png" in msg and entry["sha256"] in msg and got in msg and "\n" not in msg
    folder = tmp_path / "data" / "tiny" / "scene"
    assert not (folder / "im0.png").exists() and not (folder / "im0.png.part").exists()


def test_a_partial_file_is_resumed_with_a_range_request(server, tmp_path):
    files = _files()
    m = _manifest(server.root, files)
    part = tmp_path / "data" / "tiny" / "scene" / "im0.png.part"
    part.parent.mkdir(parents=True)
    part.write_bytes(files["scene/im0.png"][:123_457])
    _fetch(server, tmp_path / "data", m)
    assert (f"/{REPO}/scene/im0.png", "bytes=123457-") in server.requests
    assert (part.parent / "im0.png").read_bytes() == files["scene/im0.png"] and not part.exists()


def test_a_server_that_ignores_range_restarts_the_file(server, tmp_path):
    files = _files()
    m = _manifest(server.root, files)
    server.honour_range = False
    part = tmp_path / "data" / "tiny" / "scene" / "im0.png.part"
    part.parent.mkdir(parents=True)
    part.write_bytes(b"\0" * 1000)          # wrong bytes: appending the whole answer would be refused
    _fetch(server, tmp_path / "data", m)
    assert (f"/{REPO}/scene/im0.png", "bytes=1000-") in server.requests          # asked, answered 200
    assert (part.parent / "im0.png").read_bytes() == files["scene/im0.png"]


def test_an_optional_copy_that_cannot_be_had_is_a_warning(server, tmp_path):
    m = _manifest(server.root, _files())
    (server.root / REPO / "LICENSE.txt").unlink()
    r = _fetch(server, tmp_path / "data", m)
    assert r["fetched"] == 2 and len(r["warnings"]) == 1 and "HTTP 404" in r["warnings"][0]
    assert datasets.status("tiny", tmp_path / "data", m)["state"] == "complete"


def test_from_a_local_copy_with_the_same_check(tmp_path):
    files = _files()
    m = _manifest(tmp_path / "unused", files)
    src = tmp_path / "usb"
    for rel, data in files.items():
        (src / "tiny" / rel).parent.mkdir(parents=True, exist_ok=True)
        (src / "tiny" / rel).write_bytes(data)
    r = datasets.fetch_set("tiny", tmp_path / "data", m, source_dir=src, quiet=True)
    assert r["fetched"] == 3 and (tmp_path / "data" / "tiny" / "scene" / "im0.png").read_bytes() == files["scene/im0.png"]
    (src / "tiny" / "scene" / "calib.txt").write_bytes(b"changed\n")
    (tmp_path / "data" / "tiny" / "scene" / "calib.txt").unlink()
    with pytest.raises(DataError, match="tiny/scene/calib.txt: sha256 mismatch"):
        datasets.fetch_set("tiny", tmp_path / "data", m, source_dir=src, quiet=True)
    assert not (tmp_path / "data" / "tiny" / "scene" / "calib.txt").exists()
    (src / "tiny" / "scene" / "calib.txt").unlink()
    with pytest.raises(DataError, match=r"tiny/scene/calib.txt: not in the --from copy"):
        datasets.fetch_set("tiny", tmp_path / "data", m, source_dir=src, quiet=True)


def test_list_says_complete_partial_and_missing(server, tmp_path):
    files = _files()
    m = _manifest(server.root, files)
    m["sets"]["third"] = {"files": [dict(e) for e in m["sets"]["tiny"]["files"]]}
    _fetch(server, tmp_path / "data", m)
    (tmp_path / "data" / "third" / "scene").mkdir(parents=True)
    (tmp_path / "data" / "third" / "scene" / "calib.txt").write_bytes(files["scene/calib.txt"])
    lines = list_text(tmp_path / "data", m).splitlines()
    assert lines[0] == f"data root: {tmp_path / 'data'} (given explicitly)"
    row = {ln.split()[0]: ln.split() for ln in lines[1:4]}
    assert row["tiny"][1:3] == ["complete", "3/3"] and row["third"][1:3] == ["partial", "1/3"]
    assert row["other"][1:3] == ["missing", "0/1"]
    assert lines[-1].startswith("fetch what is missing: companion data fetch --set NAME")


def test_the_resolver_order_explicit_then_environment_then_cache(tmp_path, monkeypatch):
    monkeypatch.delenv("COMPANION_DATA", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert datasets.data_root() == tmp_path / "xdg" / "companion" / "data"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert datasets.data_root() == Path.home() / ".cache" / "companion" / "data"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("COMPANION_DATA", str(tmp_path / "env"))
    assert datasets.data_root() == tmp_path / "env"
    assert datasets.data_root(tmp_path / "given") == tmp_path / "given"
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("COMPANION_DATA", "../shared/data")           # as CI sets it: made absolute
    assert datasets.data_root() == tmp_path.parent / "shared" / "data"
    # find_set looks in the one root only: a set in the cache is not used while COMPANION_DATA is set
    m = {"sets": {"s": {"files": [{"path": "a", "bytes": 2, "sha256": "", "url": ""}]}}}
    (tmp_path / "xdg" / "companion" / "data" / "s").mkdir(parents=True)
    (tmp_path / "xdg" / "companion" / "data" / "s" / "a").write_bytes(b"ok")
    assert datasets.available("s", manifest=m) is None
    monkeypatch.delenv("COMPANION_DATA")
    assert datasets.available("s", manifest=m) == tmp_path / "xdg" / "companion" / "data" / "s"
    (tmp_path / "xdg" / "companion" / "data" / "s" / "a").write_bytes(b"o")   # the wrong size
    assert datasets.available("s", manifest=m) is None


def test_a_missing_set_is_one_line_naming_the_fetch_command(tmp_path, monkeypatch):
    monkeypatch.setenv("COMPANION_DATA", str(tmp_path / "nothing"))
    with pytest.raises(DataError) as err:
        datasets.find_set("middlebury")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("data set 'middlebury2014' missing in ")
    assert str(tmp_path / "nothing" / "middlebury2014") in msg and "$COMPANION_DATA" in msg
    assert "`companion data fetch --set middlebury2014`" in msg and "--from DIR" in msg
    with pytest.raises(DataError, match="unknown data set 'nope'"):
        datasets.find_set("nope")


def test_the_manifest_names_each_file_once_with_its_origin_at_a_commit():
    m = datasets.load_manifest()
    assert set(m["sets"]) == {"middlebury2014", "middlebury2001_2003", "zed2i_depth_sample", "zed_stereo_pairs"}
    mb = {e["path"]: e for e in m["sets"]["middlebury2014"]["files"]}
    assert len(mb) == 75 and sum(e["bytes"] for e in mb.values()) == 34242491
    assert mb["Teddy/im0.png"]["url"].endswith("/input_images/trainingQ/Teddy/im0.png")
    assert mb["Teddy/disp0GT.pfm"]["url"].endswith("/input_images/groundTruthLeft/Teddy/disp0GT.pfm")
    for s in m["sets"].values():
        for e in s["files"]:
            assert re.fullmatch(ORIGIN + r"[^/]+/[^/]+/[0-9a-f]{40}/.+", e["url"]) and len(e["sha256"]) == 64


def test_the_commands_read_data_through_the_resolver(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("COMPANION_DATA", str(tmp_path / "nothing"))
    assert main(["data", "list"]) == 0
    out = capsys.readouterr().out
    assert f"data root: {tmp_path / 'nothing'} (from $COMPANION_DATA)" in out
    assert re.search(r"middlebury2014 +missing +0/75", out)
    assert main(["data", "list", "--dir", str(tmp_path / "other")]) == 0
    assert str(tmp_path / "other" / "zed_stereo_pairs") in capsys.readouterr().out
    assert main(["data", "fetch", "--set", "nope", "--quiet"]) == 2
    assert "--set nope: unknown data set" in capsys.readouterr().err
    assert main(["eval", "--model", "none", "--data", "middlebury", "--screen-frames", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "companion data fetch --set middlebury2014" in err
    from companion.commands import bench
    with pytest.raises(DataError, match="companion data fetch --set middlebury2014"):
        bench.run_bench(parts=("uvc",))


def test_fetch_from_a_copy_of_a_real_set_through_the_command(tmp_path, capsys):
    src = need_set("zed2i_depth_sample")
    rc = main(["data", "fetch", "--set", "zed2i_depth_sample", "--from", str(src.parent), "--dir", str(tmp_path),
               "--quiet"])
    assert rc == 0 and "zed2i_depth_sample: complete" in capsys.readouterr().out
    assert (tmp_path / "zed2i_depth_sample" / "zed_depth.npy").read_bytes() == (src / "zed_depth.npy").read_bytes()
