"""SIGTERM (`docker stop`, `timeout`, systemd) is handled like Ctrl-C by the console script:
work in progress is closed or removed, nothing hidden is left behind, exit status 130."""
import http.server
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import pytest

from conftest import NYU_XXS, serve_directory

REPO = Path(__file__).resolve().parents[1]
NYU_TEST = REPO.parent / "shared" / "data" / "images" / "nyu_test"


def _start(args, env=None):
    return subprocess.Popen([sys.executable, "-m", "meter_edge"] + args, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, **(env or {})))


def _holds_file_over(folder, size):
    """True when ``folder`` holds a file larger than ``size`` bytes. Files may vanish between
    the listing and the stat (the writers' probe and temporary files): those are skipped."""
    if not folder.is_dir():
        return False
    for p in folder.iterdir():
        try:
            if p.stat().st_size > size:
                return True
        except FileNotFoundError:
            pass
    return False


def _wait_for(predicate, proc, timeout=60.0):
    t0 = time.monotonic()
    while not predicate():
        if proc.poll() is not None:
            pytest.fail("finished before the signal: %s" % proc.communicate())
        if time.monotonic() - t0 > timeout:
            proc.kill()
            pytest.fail("timed out waiting")
        time.sleep(0.01)


class _Stalling(http.server.BaseHTTPRequestHandler):
    """Sends the checkpoint's length and its first 64 KiB, then stalls (a slow mirror)."""

    def do_GET(self):
        data = NYU_XXS.read_bytes()
        self.send_response(200)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data[:65536])
        self.wfile.flush()
        self.server.stop.wait(60)

    def log_message(self, *args):
        pass


def test_sigterm_during_a_download_leaves_nothing_in_the_cache(tmp_path):
    url, server = serve_directory(None, _Stalling)
    server.stop = threading.Event()      # set before the first request: the stalled handler ends
    home = tmp_path / "home"
    try:
        proc = _start(["weights", "fetch", "nyu-xxs"], env={"METER_EDGE_HOME": str(home), "METER_EDGE_WEIGHTS_URL": url})
        weights = home / "weights"
        _wait_for(lambda: _holds_file_over(weights, 0), proc)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        server.stop.set()
        server.shutdown()
        server.server_close()
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "error: interrupted" and "Traceback" not in err
    assert list(weights.iterdir()) == []


def test_sigterm_during_a_video_keeps_what_was_written(nyu_xxs_onnx, tmp_path):
    video = tmp_path / "long.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    frames = [cv2.resize(cv2.imread(str(p)), (64, 48), interpolation=cv2.INTER_AREA)
              for p in sorted(NYU_TEST.glob("*.png"))[:10]]
    for i in range(3000):
        w.write(frames[i % len(frames)])
    w.release()
    out = tmp_path / "out"
    proc = _start(["infer", str(video), "--model", str(nyu_xxs_onnx), "-o", str(out), "--threads", "1"])
    _wait_for(lambda: _holds_file_over(out, 20000), proc)
    proc.send_signal(signal.SIGTERM)
    stdout, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == (
        "error: interrupted after 1 of 1 inputs: every file written is complete (the video long.avi ends at its "
        "last frame written), the rest was not started")
    names = sorted(p.name for p in out.iterdir())
    assert names == ["long_color.avi"], names                   # no hidden .part file
    cap = cv2.VideoCapture(str(out / "long_color.avi"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert 0 < n < 3000                                         # a playable, shorter video


@pytest.mark.parametrize("as_json", [False, True])
def test_an_interrupted_folder_run_counts_the_inputs_it_was_given(nyu_xxs_onnx, tmp_path, as_json):
    """The summary (and --json's count) says N of the 300 inputs, as the error line does, not N of
    those started."""
    src = tmp_path / "many"
    src.mkdir()
    small = cv2.resize(cv2.imread(str(sorted(NYU_TEST.glob("*.png"))[0])), (64, 48), interpolation=cv2.INTER_AREA)
    for i in range(300):
        cv2.imwrite(str(src / ("%03d.png" % i)), small)
    out = tmp_path / "out"
    proc = _start(["infer", str(src), "--model", str(nyu_xxs_onnx), "-o", str(out), "--threads", "1"]
                  + (["--json"] if as_json else []))
    _wait_for(lambda: out.is_dir() and len(list(out.glob("*.npy"))) >= 3, proc)
    proc.send_signal(signal.SIGTERM)
    stdout, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    m = re.fullmatch(r"error: interrupted after (\d+) of 300 inputs: every file written is complete, the rest "
                     r"was not started", err.strip().splitlines()[-1])
    assert m, err
    started = int(m.group(1))
    assert 3 <= started < 300
    if as_json:
        d = json.loads(stdout)
        assert d["count"] == 300 and d["ok"] + d["failed"] == started and d["interrupted"] is True
    else:
        assert re.match(r"wrote %d of 300 inputs, %d images, " % (started, started), stdout.strip().splitlines()[-1])


def test_an_interrupt_outside_a_commands_handler_is_one_line_and_130(monkeypatch, capsys):
    # e.g. Ctrl-C just after `export` printed "gate PASSED" and returned: no traceback, status 130
    import meter_edge.cli as cli

    def interrupted(**kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "app", interrupted)
    before = signal.getsignal(signal.SIGTERM)       # main() installs its SIGTERM handler: put it back
    try:
        with pytest.raises(SystemExit) as exc:
            cli.main()
    finally:
        signal.signal(signal.SIGTERM, before)
    assert exc.value.code == 130 and capsys.readouterr().err == "error: interrupted\n"
