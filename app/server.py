"""The Gradio Blocks page: it only wires components to app.handlers (which hold the logic) and turns every
`UserError` into a visible `gr.Error`, so the server keeps serving the next request."""
import functools
import html
import inspect
import logging
import traceback
from dataclasses import dataclass, field
from typing import Callable

from app import handlers
from app.samples import Sample, by_name, default_sample
from app.session import MODEL_NAMES, RunSettings, Session
from ivf.degradation import COLOR_MODES
from ivf.errors import UserError

log = logging.getLogger("ivf.app")

MODEL_LABELS = {"sgbm": "SGBM (OpenCV)", "ivf": "IVF-AStereo", "igev": "IGEV-Stereo", "mc": "MC-Stereo",
                "mc+a": "MC-Stereo+A"}
SOURCE_SAMPLE, SOURCE_UPLOAD = "bundled pair", "my upload"
# the shipped small models were trained with 8 iterations and phase 2 from iteration 4 (their configs)
DEFAULT_MODELS, DEFAULT_PHASE2, DEFAULT_ITERS = ("sgbm", "ivf"), 4, 8
HELP = """**How to use.** Pick a bundled pair (gallery) or upload your own (left, right — the right may really be
smaller or grey —, optional GT disparity and calibration). Set the asymmetry of the right view (downsampling
factor k, colour, blur/noise/JPEG), tick models, press **Run**. SGBM appears first, then every network iteration
streams into the Rerun viewer below. Click the left image to probe the matching costs at a pixel (answered from
the cached run, no re-run). **Sweep k** plots EPE against k for the ticked models."""


@dataclass
class PageConfig:
    """What the page embeds: rerun_url (web viewer page, None = not embedded), viser_url, notes shown on top."""

    rerun_url: str | None = None
    viser_url: str | None = None
    notes: list[str] = field(default_factory=list)
    max_file_mb: int = 25


def _as_gr_error(fn: Callable) -> Callable:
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


def _file_path(f) -> str | None:
    """gr.File value (path string, dict or FileData) -> path or None."""
    if f is None:
        return None
    if isinstance(f, (list, tuple)):
        f = f[0] if f else None
    if isinstance(f, dict):
        return f.get("path") or f.get("name")
    return getattr(f, "path", None) or getattr(f, "name", None) or str(f)


def build_demo(session: Session, samples: list[Sample], config: PageConfig | None = None):
    """The page (gr.Blocks, not launched). Event api names: run, sweep, probe, preview, checkpoint."""
    import gradio as gr
    import pandas as pd

    config = config or PageConfig()
    first = default_sample(samples)

    def resolve_pair(source, sample_name, left_f, right_f, gt_f, calib_f):
        if source == SOURCE_UPLOAD or not samples:
            if not _file_path(left_f) or not _file_path(right_f):
                raise UserError("upload a left and a right image (or choose a bundled pair)")
            return handlers.load_upload_pair(_file_path(left_f), _file_path(right_f), _file_path(gt_f),
                                             _file_path(calib_f), max_pixels=session.max_pixels,
                                             max_upload_bytes=session.max_upload_bytes)
        return handlers.load_sample_pair(by_name(samples, sample_name or first.name), max_pixels=session.max_pixels)

    def settings_from(factor, color, blur, noise, jpeg, models, iters, phase2, probe_text, cases):
        return RunSettings(models=tuple(models or ()), factor=float(factor), color=color, blur_sigma=float(blur or 0),
                           noise_sigma=float(noise or 0), jpeg_quality=int(jpeg) if jpeg else None,
                           iters=int(iters), phase2_start=int(phase2) if phase2 else None,
                           probe=handlers.parse_probe(probe_text), probe_cases=bool(cases))

    def probe_outputs(p: handlers.ProbeResult | None):
        if p is None:
            return "", pd.DataFrame({"disparity": [], "probability": [], "series": []})
        df = pd.DataFrame(p.rows) if p.rows else pd.DataFrame({"disparity": [], "probability": [], "series": []})
        return p.markdown, df

    def status_md(u: handlers.RunUpdate) -> str:
        warn = "".join(f"\n> ⚠️ {w}" for w in u.warnings)
        return f"**{u.status}** ({u.elapsed_s:.1f} s){warn}"

    # ------------------------------------------------------------------ handlers bound to this page
    @_as_gr_error
    def preview(source, sample_name, left_f, right_f, gt_f, calib_f):
        try:
            pair = resolve_pair(source, sample_name, left_f, right_f, gt_f, calib_f)
        except UserError as exc:  # previews fire while files are still arriving: say it quietly
            return gr.skip(), f"_{exc}_"
        info = [f"**{pair.name}** — {pair.left.shape[1]}x{pair.left.shape[0]}",
                "GT: yes" if pair.gt is not None else "GT: none",
                "calibration: yes" if pair.calib is not None else "calibration: none"]
        if pair.licence:
            info.append(f"licence: {pair.licence}")
        return pair.left, " · ".join(info) + "".join(f"\n> {n}" for n in pair.notices)

    @_as_gr_error
    def run(source, sample_name, left_f, right_f, gt_f, calib_f, factor, color, blur, noise, jpeg, models, iters,
            phase2, probe_text, cases, progress=gr.Progress()):
        pair = resolve_pair(source, sample_name, left_f, right_f, gt_f, calib_f)
        settings = settings_from(factor, color, blur, noise, jpeg, models, iters, phase2, probe_text, cases)
        for u in handlers.run_stream(session, pair, settings):
            if u.iteration:
                progress((u.iteration, settings.iters), desc=f"{u.model}: iteration")
            md, df = probe_outputs(u.probe)
            metrics = pd.DataFrame(u.metrics) if u.metrics else pd.DataFrame()
            yield (status_md(u), u.gallery, metrics, u.files if u.done else None, md if u.done else gr.skip(),
                   df if u.done else gr.skip(), u.run_id)

    def probe_at(run_id, x: int, y: int):
        if not run_id:
            return f"{x}, {y}", "_probe pixel set: press Run to see the costs there_", gr.skip()
        md, df = probe_outputs(handlers.probe_run(session, run_id, x, y))
        return f"{x}, {y}", md, df

    @_as_gr_error
    def probe_click(run_id, evt: gr.SelectData):
        if evt is None or evt.index is None:
            raise UserError("click inside the left image")
        return probe_at(run_id, int(evt.index[0]), int(evt.index[1]))

    @_as_gr_error
    def probe_submit(run_id, probe_text):
        xy = handlers.parse_probe(probe_text)
        if xy is None:
            raise UserError("give the probe pixel as x, y (or click the left image)")
        return probe_at(run_id, *xy)

    @_as_gr_error
    def sweep(source, sample_name, left_f, right_f, gt_f, calib_f, factor, color, blur, noise, jpeg, models,
              iters, phase2, factors_text):
        from ivf.evaluation.sweep import parse_factors

        pair = resolve_pair(source, sample_name, left_f, right_f, gt_f, calib_f)
        settings = settings_from(factor, color, blur, noise, jpeg, models, iters, phase2, None, False)
        factors = parse_factors(factors_text or "1:8:1")
        for u in handlers.sweep_stream(session, pair, settings, factors):
            df = pd.DataFrame(u.rows) if u.rows else pd.DataFrame({"factor": [], "epe": [], "model": []})
            yield f"**{u.status}**", df, df, u.rrd

    @_as_gr_error
    def set_checkpoint(model_name, ckpt_file):
        path = _file_path(ckpt_file)
        session.set_checkpoint(model_name, path)
        if path is None:
            return f"{model_name}: back to the default weights"
        _, label = session.model(model_name)  # loads now: a checkpoint that does not fit fails here, visibly
        return f"{model_name}: {label}"

    def pick_sample(evt: gr.SelectData):
        name = samples[evt.index].name if samples and evt.index is not None else (first.name if first else None)
        return SOURCE_SAMPLE, name

    # ------------------------------------------------------------------ layout
    with gr.Blocks(title="IVF-AStereo explorer") as demo:
        gr.Markdown("# IVF-AStereo explorer — asymmetric stereo matching")
        gr.Markdown(HELP)
        for note in config.notes:
            gr.Markdown(f"> {note}")
        run_id = gr.State(None)
        with gr.Row():
            with gr.Column(scale=2, min_width=360):
                with gr.Tab("bundled pairs"):
                    gallery_samples = gr.Gallery(value=[(str(s.left), s.caption) for s in samples], columns=3,
                                                 height=220, allow_preview=False, label="examples (click one)",
                                                 show_label=True)
                    sample_name = gr.Dropdown([s.name for s in samples], value=first.name if first else None,
                                              label="bundled pair")
                with gr.Tab("upload"):
                    left_f = gr.File(label="left image (full quality)", type="filepath")
                    right_f = gr.File(label="right image (may be smaller or grey)", type="filepath")
                    gt_f = gr.File(label="GT disparity (optional: .npy / .pfm / KITTI .png)", type="filepath")
                    calib_f = gr.File(label="calibration (optional: calib.json / Middlebury calib.txt)",
                                      type="filepath")
                source = gr.Radio([SOURCE_SAMPLE, SOURCE_UPLOAD], value=SOURCE_SAMPLE if samples else SOURCE_UPLOAD,
                                  label="use")
                with gr.Group():
                    factor = gr.Slider(1, 8, value=4, step=0.25, label="downsampling factor k of the right view")
                    color = gr.Dropdown(list(COLOR_MODES), value="gray", label="colour of the right view")
                    with gr.Row():
                        blur = gr.Number(0, label="blur σ (px)", minimum=0)
                        noise = gr.Number(0, label="noise σ (grey levels)", minimum=0)
                        jpeg = gr.Number(0, label="JPEG quality (0 = off)", minimum=0, maximum=100, precision=0)
                models = gr.CheckboxGroup([(MODEL_LABELS[m], m) for m in MODEL_NAMES], value=list(DEFAULT_MODELS),
                                          label="models")
                with gr.Row():
                    iters = gr.Slider(1, 32, value=DEFAULT_ITERS, step=1, label="iterations")
                    phase2 = gr.Slider(1, 33, value=DEFAULT_PHASE2, step=1, label="IVF phase-2 start")
                with gr.Row():
                    probe_text = gr.Textbox("", label="probe pixel x, y (or click the left image)", scale=2)
                    cases = gr.Checkbox(True, label="cost cases (ideal / asym / degraded)", scale=1)
                with gr.Row():
                    run_btn = gr.Button("Run", variant="primary")
                    sweep_btn = gr.Button("Sweep k")
                with gr.Accordion("checkpoints", open=False):
                    ckpt_model = gr.Dropdown([m for m in MODEL_NAMES if m != "sgbm"], value="ivf", label="model")
                    ckpt_file = gr.File(label="checkpoint (.pt / .pth)", type="filepath")
                    ckpt_status = gr.Markdown()
            with gr.Column(scale=3, min_width=480):
                left_img = gr.Image(value=first.left if first else None, type="numpy", interactive=False,
                                    label="left view — click to probe a pixel", format="png")
                pair_info = gr.Markdown()
                status = gr.Markdown("press **Run**")
                outputs = gr.Gallery(label="disparities and error maps", columns=3, height=360, format="png")
                metrics = gr.Dataframe(label="metrics (EPE px, D1 %, bad-3 %, seconds)", interactive=False)
                with gr.Row():
                    probe_md = gr.Markdown()
                    probe_plot = gr.LinePlot(x="disparity", y="probability", color="series",
                                             label="cost distribution at the probe (softmax over disparity)",
                                             height=260)
                with gr.Accordion("downloads: disparity PFM / 16-bit PNG, point cloud PLY, the run's .rrd",
                                  open=False):
                    files = gr.File(label="files of the last run", file_count="multiple", interactive=False)
        with gr.Tab("Rerun (iterations, cost probe, 3D)"):
            if config.rerun_url:
                gr.HTML(f'<iframe src="{html.escape(config.rerun_url)}" style="width:100%;height:760px;border:0" '
                        'allow="fullscreen"></iframe>')
                gr.Markdown(f"[open the viewer in its own tab]({config.rerun_url})")
            else:
                gr.Markdown("the Rerun viewer is not embedded (started with --spawn, --connect or --no-rerun); "
                            "every run is still saved as an .rrd in the downloads")
        with gr.Tab("3D point clouds (viser)"):
            if config.viser_url:
                gr.HTML(f'<iframe src="{html.escape(config.viser_url)}" style="width:100%;height:700px;border:0">'
                        '</iframe>')
                gr.Markdown(f"[open viser in its own tab]({config.viser_url})")
            else:
                gr.Markdown("viser is off (--no-viser)")

        with gr.Accordion("severity sweep (EPE against k; press 'Sweep k')", open=False) as sweep_box:
            sweep_factors = gr.Textbox("1:8:1", label="factors (list 1,2,4 or range start:stop:step)")
            sweep_status = gr.Markdown()
            sweep_plot = gr.LinePlot(x="factor", y="epe", color="model", label="EPE against k", height=280)
            sweep_table = gr.Dataframe(interactive=False, label="sweep rows")
            sweep_file = gr.File(label="sweep .rrd", interactive=False)
        pair_inputs = [source, sample_name, left_f, right_f, gt_f, calib_f]
        knob_inputs = [factor, color, blur, noise, jpeg, models, iters, phase2]
        gallery_samples.select(pick_sample, None, [source, sample_name], api_name=False)
        for comp in (sample_name, source, left_f, right_f, gt_f, calib_f):
            comp.change(preview, pair_inputs, [left_img, pair_info], api_name=False if comp is not source else "preview",
                        concurrency_limit=4, show_progress="hidden")
        left_f.upload(lambda: SOURCE_UPLOAD, None, source, api_name=False)
        run_btn.click(run, pair_inputs + knob_inputs + [probe_text, cases],
                      [status, outputs, metrics, files, probe_md, probe_plot, run_id], api_name="run",
                      concurrency_limit=1, concurrency_id="heavy")
        left_img.select(probe_click, [run_id], [probe_text, probe_md, probe_plot], api_name=False,
                        concurrency_limit=4)
        probe_text.submit(probe_submit, [run_id, probe_text], [probe_text, probe_md, probe_plot], api_name="probe",
                          concurrency_limit=4)
        sweep_btn.click(lambda: gr.Accordion(open=True), None, sweep_box, api_name=False, queue=False)
        sweep_btn.click(sweep, pair_inputs + knob_inputs + [sweep_factors],
                        [sweep_status, sweep_plot, sweep_table, sweep_file], api_name="sweep",
                        concurrency_limit=1, concurrency_id="heavy")
        ckpt_file.change(set_checkpoint, [ckpt_model, ckpt_file], ckpt_status, api_name="checkpoint",
                         concurrency_limit=1, concurrency_id="heavy")
        demo.load(preview, pair_inputs, [left_img, pair_info], api_name=False)
    demo.queue(default_concurrency_limit=1)
    return demo


def launch(demo, *, host: str = "127.0.0.1", port: int | None = 7860, max_file_mb: int = 25,
           block: bool = True, allowed_paths: list[str] | None = None, inbrowser: bool = False):
    """Launch on host:port (127.0.0.1 unless told otherwise); uploads are limited to max_file_mb.

    Returns (app, local_url, share_url) like gr.Blocks.launch; block=False returns at once (tests)."""
    return demo.launch(server_name=host, server_port=port, prevent_thread_lock=not block, quiet=not block,
                       show_error=False, max_file_size=f"{int(max_file_mb)}mb", ssr_mode=False,
                       allowed_paths=allowed_paths, inbrowser=inbrowser, footer_links=["api"])
