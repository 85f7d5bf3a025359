"""The app under load, through gradio_client: N concurrent Runs on distinct settings, repeated for several
rounds; every run must finish with a finite EPE for every model, and the server's memory must not grow with
the number of distinct runs (its result cache is bounded by bytes, its runs by count).

usage: .venv/bin/python benchmarks/app_load.py [--clients 8] [--rounds 3] [--models sgbm,ivf] [--iters 8]
           [--threads 2] [--cache-mb 1024]

The app (real models, shipped weights, no live Rerun viewer, no viser) runs as `ivf app` in a process of
its own (`--server process`, the default: the RSS printed is the server's alone, as a user runs it) or in
this one (`--server thread`: the gradio_client clients' memory is then counted too). Prints per round: wall
time, slowest first update (what a queued user waits before seeing anything), RSS after the round, and the
ratio to the RSS after the first run; at the end, the RSS once the load is over (one more run alone).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def rss_mb(pid: int | str = "self") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class ServerProcess:
    """`ivf app` in a child process on a free port; `url`, `pid`, `close()`."""

    def __init__(self, out: str, threads: int, cache_mb: int, timeout_s: float = 300.0):
        import socket
        import subprocess
        import urllib.request

        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{port}/"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ivf.cli", "app", "--port", str(port), "--no-rerun", "--no-viser", "--out", out,
             "--threads", str(threads), "--cache-mb", str(cache_mb)], stdout=subprocess.DEVNULL)
        self.pid = self.proc.pid
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"ivf app exited with {self.proc.returncode} before serving")
            try:
                urllib.request.urlopen(self.url, timeout=2).close()
                return
            except OSError:
                time.sleep(0.5)
        self.close()
        raise RuntimeError(f"ivf app did not answer at {self.url} within {timeout_s:.0f} s")

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except Exception:  # noqa: BLE001 - a server that ignores SIGTERM is killed
            self.proc.kill()


def one_run(url: str, models: list[str], factor: float, iters: int) -> dict:
    import gradio_client

    client = gradio_client.Client(url, verbose=False)
    t0 = time.perf_counter()
    job = client.submit("bundled pair", None, None, None, None, None, factor=factor, color="gray", blur=0, noise=0,
                        jpeg=0, models=models, iters=iters, phase2=4, probe_text="", cases=False, api_name="/run")
    first = None
    statuses = []
    for out in job:
        first = first or time.perf_counter() - t0
        statuses.append(out[0])
    outs = job.outputs()
    if not outs or "done" not in statuses[-1]:
        exc = job.exception()
        return {"factor": factor, "first_s": first, "total_s": time.perf_counter() - t0, "done": False,
                "epe": {}, "queued": False, "error": f"{type(exc).__name__}: {exc}" if exc else statuses[-1:]}
    final = outs[-1]
    rows = final[2]["data"]
    return {"factor": factor, "first_s": first, "total_s": time.perf_counter() - t0, "done": "done" in statuses[-1],
            "epe": {r[0]: r[3] for r in rows}, "queued": any("waiting" in s for s in statuses)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--models", default="sgbm,ivf")
    ap.add_argument("--iters", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache-mb", type=int, default=1024)
    ap.add_argument("--server", choices=("process", "thread"), default="process",
                    help="the app in its own process (default) or in this one")
    args = ap.parse_args(argv)
    models = args.models.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        if args.server == "process":
            handle = ServerProcess(tmp, args.threads, args.cache_mb)
            pid = handle.pid
        else:
            from app.cli import parse, start_app

            ns = parse(["--port", "0", "--no-rerun", "--no-viser", "--out", tmp, "--threads", str(args.threads),
                        "--cache-mb", str(args.cache_mb)])
            handle, pid = start_app(ns), "self"
        try:
            base = one_run(handle.url, models, 1.0, args.iters)
            rss0 = rss_mb(pid)
            print(f"after the first run: RSS {rss0:.0f} MB (EPE {base['epe']})")
            print("| round | runs | wall s | slowest first update s | all done, EPE finite | RSS MB | RSS / first |")
            print("|---|---|---|---|---|---|---|")
            ok = True
            for r in range(args.rounds):
                # all distinct across rounds, inside the page's k range (1, 8]
                factors = [1.125 + 0.125 * ((r * args.clients + i) % 56) for i in range(args.clients)]
                t = time.perf_counter()
                with ThreadPoolExecutor(args.clients) as pool:
                    res = list(pool.map(lambda f: one_run(handle.url, models, f, args.iters), factors))
                good = all(x["done"] and all(v is not None and v == v for v in x["epe"].values()) for x in res)
                for x in res:
                    if "error" in x:
                        print(f"  k = {x['factor']}: {x['error']}")
                ok &= good
                rss = rss_mb(pid)
                print(f"| {r + 1} | {len(res)} | {time.perf_counter() - t:.1f} | "
                      f"{max(x['first_s'] or float('nan') for x in res):.2f} | {'yes' if good else 'NO'} | {rss:.0f} | "
                      f"{rss / rss0:.2f} |")
                held = getattr(getattr(getattr(handle, "demo", None), "state_holder", None), "session_data", None)
                if held is not None:  # Gradio keeps a SessionState (page config + last outputs) per session
                    print(f"  Gradio sessions held: {len(held)}")
            again = one_run(handle.url, models, 1.0, args.iters)
            same = again["epe"] == base["epe"]
            print(f"the first settings again: EPE {'identical' if same else 'DIFFERENT'} ({again['epe']})")
            rss = rss_mb(pid)  # the load is over: what the server keeps, not what concurrent requests hold
            print(f"after the load (that one run alone): RSS {rss:.0f} MB, {rss / rss0:.2f}x the first run")
            if args.server == "thread":
                cache = handle.session.cache
                print(f"session cache: {len(cache)} results, {cache.nbytes / 2**20:.0f} MB")
        finally:
            handle.close()
    return 0 if ok and same else 1


if __name__ == "__main__":
    sys.exit(main())
