"""`ivf app`: the interactive explorer — a Gradio page with the Rerun web viewer and viser embedded.

Every server binds 127.0.0.1 unless --host says otherwise. `start_app` is also what tests and
tools/screenshot.py use (it returns handles they can close).
"""
from __future__ import annotations

import argparse
import logging
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `ivf app` (no heavy imports here)."""
    net = parser.add_argument_group("servers (all bind --host)")
    net.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1: this machine only)")
    net.add_argument("--port", type=int, default=7860, help="Gradio page port (default 7860; 0 = any free port)")
    net.add_argument("--viser-port", type=int, default=8080, help="viser 3D view port (default 8080; 0 = free)")
    net.add_argument("--rerun-port", type=int, default=9876, help="Rerun gRPC port (default 9876; 0 = free)")
    net.add_argument("--rerun-web-port", type=int, default=9090, help="Rerun web viewer port (default 9090)")
    viewer = parser.add_argument_group("Rerun viewer (default: the web viewer embedded in the page)")
    how = viewer.add_mutually_exclusive_group()
    how.add_argument("--spawn", action="store_true", help="open a native Rerun viewer instead (needs a display)")
    how.add_argument("--connect", metavar="URL", help="log to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    how.add_argument("--no-rerun", action="store_true", help="no live viewer (runs are still saved as .rrd)")
    viewer.add_argument("--rerun-backend", choices=("cli", "sdk"), default="cli",
                        help="cli: the rerun binary serves gRPC and the viewer on --host (default); "
                             "sdk: in-process (its web viewer binds all interfaces)")
    parser.add_argument("--no-viser", action="store_true", help="do not start the viser 3D view")
    models = parser.add_argument_group("models")
    models.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                        help="weights for a model, e.g. ivf=ckpt.pt (repeatable; default: the shipped ones)")
    models.add_argument("--size", default="small", help="network size: small or full")
    models.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    models.add_argument("--device", default="cpu", help="torch device (cpu, cuda, ...)")
    models.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    limits = parser.add_argument_group("inputs and outputs")
    limits.add_argument("--samples", type=Path, default=None, help="folder of bundled pairs (default assets/samples)")
    limits.add_argument("--out", type=Path, default=None, help="where runs (.rrd, PFM, PLY) go (default: a temp dir)")
    limits.add_argument("--max-pixels", type=int, default=640_000, help="downscale larger images (default 640000)")
    limits.add_argument("--max-upload-mb", type=int, default=25, help="upload size limit in MB (default 25)")
    limits.add_argument("--cache-mb", type=int, default=1024,
                        help="memory for finished results that a repeated Run or a pixel click reuses (default 1024)")
    parser.add_argument("--open-browser", action="store_true", help="open the page in a browser")


@dataclass
class AppHandle:
    """A started app: its URLs and what to close."""

    url: str
    session: object
    demo: object
    hub: object | None = None
    viser: object | None = None
    closers: list = field(default_factory=list)

    def close(self) -> None:
        """Stop the Gradio server, viser and the Rerun viewer this app started."""
        for fn in (getattr(self.demo, "close", None),
                   getattr(self.viser, "stop", None), getattr(self.hub, "close", None), *self.closers):
            if fn is not None:
                try:
                    fn()
                except Exception:  # closing must not hide the reason we are closing
                    logging.getLogger("ivf.app").exception("while closing")


def _parse_checkpoints(items: list[str]) -> dict[str, Path]:
    from ivf.errors import UserError
    from ivf.models import NETWORKS

    out = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or name.strip() not in NETWORKS:
            raise UserError(f"--checkpoint {item!r}: write NAME=PATH with NAME one of {', '.join(NETWORKS)}")
        if not Path(path).is_file():
            raise UserError(f"--checkpoint {item!r}: no such file {path}")
        out[name.strip()] = Path(path)
    return out


def _start_viewer(args: argparse.Namespace, notes: list[str]):
    """(hub or None, the URL runs log to or None, the web viewer page or None) as --connect / --spawn /
    --no-rerun say (default: a web viewer hub on --host)."""
    from ivf import rerun_log
    from ivf.errors import UserError

    if args.connect:
        viewer_url = rerun_log.check_viewer_url(args.connect)
        if not rerun_log.viewer_reachable(viewer_url, timeout_s=2.0):
            raise UserError(f"no Rerun viewer answers at {viewer_url}: start one (e.g. `rerun`) or drop --connect")
        notes.append(f"runs are sent to the Rerun viewer at {viewer_url}")
        return None, viewer_url, None
    if args.spawn:
        notes.append("runs are shown in the native Rerun viewer that was spawned")
        return None, rerun_log.spawn_native_viewer(args.rerun_port or 9876), None
    if args.no_rerun:
        return None, None, None
    try:
        hub = rerun_log.start_viewer_hub(args.host, args.rerun_port, args.rerun_web_port, backend=args.rerun_backend)
    except RuntimeError as exc:
        raise UserError(str(exc)) from exc
    return hub, hub.grpc_url, hub.web_url


def _start_viser(args: argparse.Namespace, export_dir: Path, hub):
    """The viser view, or None with --no-viser (closes the hub when viser cannot listen)."""
    if args.no_viser:
        return None
    from app.viser_view import ViserView
    from ivf.errors import UserError

    try:
        return ViserView(host=args.host, port=args.viser_port, export_dir=export_dir, per_client=True)
    except OSError as exc:
        if hub is not None:
            hub.close()
        raise UserError(f"viser could not listen on {args.host}:{args.viser_port} ({exc}); "
                        "choose another --viser-port or --no-viser") from exc


def start_app(args: argparse.Namespace, *, block: bool = False, session_kwargs: dict | None = None) -> AppHandle:
    """Start the viewer hub, viser and the page as `args` say; returns an AppHandle (block=True serves until
    Ctrl-C and then closes everything)."""
    from app import samples as sample_mod
    from app.server import DEFAULT_MODELS, DEFAULT_PHASE2, PageConfig, build_demo, launch
    from app.session import Session
    from ivf.errors import UserError

    os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
    from app.session import limit_malloc_arenas

    limit_malloc_arenas()  # before the servers start their threads: memory freed by a run is reused
    if args.threads:
        import torch

        torch.set_num_threads(int(args.threads))
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="ivf-app-"))
    notes: list[str] = []
    hub, viewer_url, rerun_page = _start_viewer(args, notes)
    session = Session(out, device=args.device, size=args.size, precision=args.precision,
                      checkpoints=_parse_checkpoints(args.checkpoint), viewer_url=viewer_url,
                      max_pixels=args.max_pixels, max_upload_bytes=args.max_upload_mb * 2**20,
                      cache_bytes=args.cache_mb * 2**20, **(session_kwargs or {}))
    session.preload(DEFAULT_MODELS, phase2_start=DEFAULT_PHASE2)  # build in the background: the first Run is quicker
    viser_view = _start_viser(args, out / "exports", hub)
    session.viser = viser_view
    samples = sample_mod.discover(args.samples)
    if not samples:
        notes.append("no bundled pairs found in assets/samples: upload a pair")
    config = PageConfig(rerun_url=rerun_page, viser_url=viser_view.url if viser_view else None, notes=notes,
                        max_file_mb=args.max_upload_mb)
    demo = build_demo(session, samples, config)
    handle = AppHandle(url="", session=session, demo=demo, hub=hub, viser=viser_view)
    try:
        allowed = [str(out)] + ([str(args.samples)] if args.samples else [str(sample_mod.SAMPLES_DIR)])
        _, url, _ = launch(demo, host=args.host, port=args.port or None, max_file_mb=args.max_upload_mb,
                           block=False, allowed_paths=allowed, inbrowser=args.open_browser)
    except OSError as exc:
        handle.close()
        raise UserError(f"the page could not listen on {args.host}:{args.port} ({exc}); choose another --port") from exc
    handle.url = url
    session.page_url = url
    if block:
        print(f"IVF-AStereo explorer: {url}")
        if rerun_page:
            print(f"  Rerun web viewer: {rerun_page}")
        if viser_view:
            print(f"  viser 3D view:    {viser_view.url}")
        print(f"  runs are saved in {out}  (Ctrl-C stops)")
        try:
            demo.block_thread()
        except KeyboardInterrupt:
            pass
        finally:
            handle.close()
    return handle


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def run(args: argparse.Namespace) -> int:
    """Serve the app until Ctrl-C (or SIGTERM); returns 0."""
    import signal

    signal.signal(signal.SIGTERM, _interrupt)  # closes the servers like Ctrl-C does
    start_app(args, block=True)
    return 0


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse `ivf app` options (for tests and scripts)."""
    parser = argparse.ArgumentParser(prog="ivf app")
    add_arguments(parser)
    return parser.parse_args(argv or [])
