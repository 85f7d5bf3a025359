"""The Gradio app: app.page's layout wired to app.events' handlers. Every `UserError` becomes a visible
`gr.Error`, so the server keeps serving the next request; handlers take the page's values as one dict and
return {field name: value} for the outputs they change."""
import functools
import inspect
import logging
import traceback
from dataclasses import dataclass, field
from typing import Callable

from app.events import Events
from app.page import DEFAULT_MODELS, DEFAULT_PHASE2, RENDERER_JS, SOURCE_UPLOAD, Page, build_page
from app.samples import Sample
from app.session import Session
from ivf.errors import UserError

log = logging.getLogger("ivf.app")
__all__ = ["DEFAULT_MODELS", "DEFAULT_PHASE2", "PageConfig", "build_demo", "launch"]
RUN_FIELDS = ("status", "outputs", "metrics", "files", "probe_md", "probe_plot", "run_id", "left_img", "probe_text",
              "viewer_links")
PROBE_FIELDS = ("probe_text", "probe_md", "probe_plot", "left_img")
SWEEP_FIELDS = ("sweep_status", "sweep_plot", "sweep_table", "sweep_file")
PAIR_FIELDS = ("source", "sample_name", "left_f", "right_f", "gt_f", "calib_f")
KNOB_FIELDS = ("factor", "color", "blur", "noise", "jpeg", "models", "iters", "phase2", "input_scale", "probe_text",
               "cases")


@dataclass
class PageConfig:
    """What the page embeds: rerun_url (web viewer page, None = not embedded), viser_url, notes shown on top."""

    rerun_url: str | None = None
    viser_url: str | None = None
    notes: list[str] = field(default_factory=list)
    max_file_mb: int = 25


def as_gr_error(fn: Callable) -> Callable:
    """Run a handler; UserError -> gr.Error(message); anything else -> gr.Error naming the failure (logged)."""
    import gradio as gr

    def convert(exc: BaseException):
        if isinstance(exc, gr.Error):
            return exc
        if isinstance(exc, UserError):
            return gr.Error(" ".join(str(exc).split()), duration=15, print_exception=False)
        log.error("internal error in %s:\n%s", fn.__name__, traceback.format_exc())
        return gr.Error(f"internal error ({type(exc).__name__}); the details are in the server log", duration=15)

    if inspect.isgeneratorfunction(fn):
        @functools.wraps(fn)
        def gen_wrapper(*args, **kwargs):
            try:
                yield from fn(*args, **kwargs)
            except Exception as exc:
                raise convert(exc) from exc
        return gen_wrapper

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except Exception as exc:
            raise convert(exc) from exc
    return wrapper


def _components(page: Page, names) -> list:
    return [c for c in (getattr(page, n) for n in names) if c is not None]


def _present(page: Page, names) -> tuple[str, ...]:
    return tuple(n for n in names if getattr(page, n) is not None)


def named(fn: Callable, names: tuple[str, ...], *extra: inspect.Parameter) -> Callable:
    """fn(values: dict[name, value], *extra) called as f(v1, v2, ...) with a signature whose parameters are
    the page's field names, so Gradio's API (gradio_client, /docs) names them too instead of value_48."""
    n = len(names)

    if inspect.isgeneratorfunction(fn):
        def wrapper(*args, **kwargs):
            yield from fn(dict(zip(names, args[:n])), *args[n:], **kwargs)
    else:
        def wrapper(*args, **kwargs):
            return fn(dict(zip(names, args[:n])), *args[n:], **kwargs)
    params = [inspect.Parameter(x, inspect.Parameter.POSITIONAL_OR_KEYWORD) for x in names]
    wrapper.__signature__ = inspect.Signature(params + list(extra))
    wrapper.__annotations__ = {p.name: p.annotation for p in extra}  # Gradio finds event-data parameters here
    wrapper.__name__ = fn.__name__
    return wrapper


def _by_component(page: Page, out: dict) -> dict:
    """{field name: value} -> {component: value} (Gradio updates only those)."""
    return {getattr(page, k): v for k, v in out.items() if getattr(page, k, None) is not None}


def _wire(page: Page, ev: Events) -> None:
    import gradio as gr

    pair_n = _present(page, PAIR_FIELDS)
    run_n = pair_n + _present(page, KNOB_FIELDS)
    sweep_n = run_n + ("sweep_factors",)
    comps = lambda names: [getattr(page, x) for x in names]  # noqa: E731

    def run(values):
        for out in ev.run(values):
            yield _by_component(page, out)

    def probe_click(values, evt: gr.SelectData):
        if evt is None or evt.index is None:
            raise UserError("click inside the left image")
        return _by_component(page, ev.probe(values, (int(evt.index[0]), int(evt.index[1]))))

    def probe_submit(values):
        return _by_component(page, ev.probe(values))

    def sweep(values):
        for out in ev.sweep(values):
            yield _by_component(page, out)

    def checkpoint(values):
        return ev.checkpoint(values)

    def preview(values):
        img, info = ev.preview(values)
        return (gr.skip() if img is None else img), info

    def pick_sample(evt: gr.SelectData):
        samples = ev.samples
        name = samples[evt.index].name if samples and evt.index is not None else (ev.first.name if ev.first else None)
        return "bundled pair", name

    select = inspect.Parameter("evt", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=gr.SelectData)
    page.gallery_samples.select(pick_sample, None, [page.source, page.sample_name], api_name=False)
    for comp in comps(pair_n):
        comp.change(named(preview, pair_n), comps(pair_n), [page.left_img, page.pair_info],
                    api_name="preview" if comp is page.source else False, concurrency_limit=4,
                    show_progress="hidden")
    page.left_f.upload(lambda: SOURCE_UPLOAD, None, page.source, api_name=False)
    # Run and Sweep queue on the Session's own lock (so a waiting page shows its place), not on Gradio's
    # Run and Sweep stream their own status line (stage, elapsed seconds, queue place), so Gradio's animated
    # progress overlay on every output is off: in a browser that renders in software it takes CPU from the run
    page.run_btn.click(as_gr_error(named(run, run_n + ("run_id", "page_id"))), comps(run_n + ("run_id", "page_id")),
                       _components(page, RUN_FIELDS), api_name="run", concurrency_limit=8, concurrency_id="runs",
                       show_progress="hidden")
    page.left_img.select(as_gr_error(named(probe_click, ("run_id",), select)), [page.run_id],
                         _components(page, PROBE_FIELDS), api_name=False, concurrency_limit=4)
    page.probe_text.submit(as_gr_error(named(probe_submit, ("run_id", "probe_text"))), [page.run_id, page.probe_text],
                           _components(page, PROBE_FIELDS), api_name="probe", concurrency_limit=4)
    page.sweep_btn.click(as_gr_error(named(sweep, sweep_n)), comps(sweep_n), _components(page, SWEEP_FIELDS),
                         api_name="sweep", concurrency_limit=8, concurrency_id="runs", show_progress="hidden")
    page.ckpt_file.change(as_gr_error(named(checkpoint, ("ckpt_model", "ckpt_file"))),
                          [page.ckpt_model, page.ckpt_file], page.ckpt_status, api_name="checkpoint",
                          concurrency_limit=1, concurrency_id="runs")
    if page.viewer_btn is not None:
        page.viewer_btn.click(ev.viewer, page.run_id, page.viewer_html, api_name=False, queue=False)
        page.viewer_btn.click(None, None, page.renderer_md, js=RENDERER_JS, api_name=False, queue=False)


def build_demo(session: Session, samples: list[Sample], config: PageConfig | None = None):
    """The page (gr.Blocks, not launched). Event api names: run, sweep, probe, preview, checkpoint."""
    import gradio as gr

    config = config or PageConfig()
    session.rerun_page = session.rerun_page or config.rerun_url
    # Gradio's own copies of served files are deleted after an hour (checked every 10 minutes)
    with gr.Blocks(title="IVF-AStereo explorer", delete_cache=(600, 3600)) as demo:
        page = build_page(samples, rerun_url=config.rerun_url, viser_url=config.viser_url, notes=config.notes)
        ev = Events(session, samples, page)
        _wire(page, ev)
        pair_n = _present(page, PAIR_FIELDS)
        demo.load(named(lambda values: ev.preview(values)[1], pair_n), [getattr(page, n) for n in pair_n],
                  page.pair_info, api_name=False)
        demo.load(lambda: _by_component(page, ev.load(config.viser_url)), None,
                  _components(page, ("page_id", "viser_html", "viser_links")), api_name=False, queue=False)
    demo.queue(default_concurrency_limit=1)
    return demo


def launch(demo, *, host: str = "127.0.0.1", port: int | None = 7860, max_file_mb: int = 25,
           block: bool = True, allowed_paths: list[str] | None = None, inbrowser: bool = False):
    """Launch on host:port (127.0.0.1 unless told otherwise); uploads are limited to max_file_mb.

    Returns (app, local_url, share_url) like gr.Blocks.launch; block=False returns at once (tests)."""
    # Gradio's own cap is looser than ours, so an upload just over --max-upload-mb reaches app.loading, whose
    # message names the file, its size and the flag (Gradio's raw ValueError does not)
    cap = int(max(2 * max_file_mb, max_file_mb + 50))
    return demo.launch(server_name=host, server_port=port, prevent_thread_lock=not block, quiet=not block,
                       show_error=False, max_file_size=f"{cap}mb", ssr_mode=False,
                       allowed_paths=allowed_paths, inbrowser=inbrowser, footer_links=["api"])
