"""`feudalnav submit --wait` shows one progress bar, not a line (and an HTTP client INFO line) a poll."""

from __future__ import annotations

import io
import logging
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import uvicorn

from api.app import create_app
from services.cli import main
from services.progress import ProgressBar, eta_text, overall_success, progress_text
from tests.test_api_support import TOKEN, api_settings, make_scheduler, make_split, metrics


def job(done: int, total: int = 600, state: str = "running", failed: int = 0, eta: float | None = 120.0) -> dict:
    return {"id": 7, "state": state, "total": total, "eta_s": eta,
            "counts": {"queued": total - done - failed, "leased": 0, "done": done, "failed": failed, "cancelled": 0}}


def test_text_names_done_total_success_and_eta() -> None:
    text = progress_text(job(150, failed=2), 25.0)
    assert "152/600 (2 failed)" in text and "success 25.0 %" in text and "ETA 2 min" in text and text.endswith("running")
    assert "[######------------------]" in text
    assert "ETA" not in progress_text(job(600, state="done"), 30.0) and "success -" in progress_text(job(0), None)
    assert eta_text(None) == "ETA -" and eta_text(30) == "ETA 30 s" and eta_text(7200) == "ETA 2.0 h"
    table = [{"curvature": "straight", "difficulty": "easy", "episodes": 3, "success": 100.0},
             {"curvature": "straight", "difficulty": "hard", "episodes": 1, "success": 0.0},
             {"curvature": "straight", "difficulty": "average", "episodes": 4, "success": 50.0}]
    assert overall_success({"table": table}) == 75.0 and overall_success({"table": []}) is None


def test_a_log_file_gets_a_line_a_tenth_and_a_terminal_one_line_redrawn() -> None:
    log = io.StringIO()
    bar = ProgressBar(log, tty=False)
    for done in range(0, 601):
        bar.update(job(done), 20.0)
    bar.update(job(600, state="done"), 21.0)
    bar.close()
    lines = log.getvalue().splitlines()
    assert 11 <= len(lines) <= 12 and lines[-1].endswith("done") and "600/600" in lines[-1]
    term = io.StringIO()
    bar = ProgressBar(term, tty=True)
    for done in range(0, 601, 7):
        bar.update(job(done), 20.0)
    bar.close()
    out = term.getvalue()
    assert out.count("\n") == 1 and out.endswith("\n") and out.count("\r") > 50


@pytest.fixture
def api(tmp_path: Path) -> Iterator[tuple[str, object]]:
    """The api under uvicorn on a free port, in a thread; yields its URL and its scheduler."""
    settings = api_settings(tmp_path)
    make_split(settings.episodes_dir, per_cell=2)
    scheduler = make_scheduler(settings)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(settings, scheduler), host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive()
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}", scheduler
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def test_submit_wait_prints_a_bar_and_the_table(api: tuple[str, object], capsys: pytest.CaptureFixture[str],
                                                caplog: pytest.LogCaptureFixture) -> None:
    url, scheduler = api
    stop = threading.Event()

    def worker() -> None:  # finishes an episode every 0.3 s, half of them successful
        n = 0
        while not stop.is_set():
            grant = scheduler.request_lease("sim-1", ["agent-1"])  # type: ignore[attr-defined]
            if grant is not None:
                scheduler.report_result(grant.lease_id, grant.job_id, grant.episode_key,  # type: ignore[attr-defined]
                                        metrics(success=float(n % 2), spl=0.5 * (n % 2)), [[0, 0, 0]])
                n += 1
            time.sleep(0.3)

    thread = threading.Thread(target=worker, daemon=True)
    thread.start()
    try:
        with caplog.at_level(logging.DEBUG):
            rc = main(["submit", "--agent", "random", "--split", "test", "--api", url, "--token", TOKEN, "--wait", "--timeout", "60"])
    finally:
        stop.set()
        thread.join(timeout=5)
    out = capsys.readouterr().out
    assert rc == 0, out
    lines = out.splitlines()
    bar_lines = [line for line in lines if line.startswith("job 1 [")]
    assert 2 <= len(bar_lines) <= 13, out  # 12 episodes over ~4 s of polls: a line a tenth at most, not a line a poll
    assert "12/12" in bar_lines[-1] and "success 50.0 %" in bar_lines[-1] and bar_lines[-1].endswith("done")
    assert "Straight" in out and "Succ" in out  # then the table, as before
    assert not [r for r in caplog.records if r.name.startswith("httpx") and r.levelno < logging.WARNING]
