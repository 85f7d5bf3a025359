"""The page's layout and nothing else: `build_page` creates the Gradio components inside an open gr.Blocks
and returns them as a `Page` (app.server wires them to app.events)."""
from __future__ import annotations

from dataclasses import dataclass

from app.samples import Sample, default_sample
from app.session import MAX_ITERS, MODEL_NAMES
from app.sinks import METRIC_COLUMNS
from ivf.degradation import COLOR_MODES

OWN_SCALE = "own"  # the input-scale choice that leaves each model its default
INPUT_SCALES = (OWN_SCALE, "0.5", "0.75", "1", "1.25", "1.5", "2")

MODEL_LABELS = {"sgbm": "SGBM (OpenCV)", "ivf": "IVF-AStereo", "igev": "IGEV-Stereo", "mc": "MC-Stereo",
                "mc+a": "MC-Stereo+A"}
SOURCE_SAMPLE, SOURCE_UPLOAD = "bundled pair", "my upload"
# the shipped small models were trained with 8 iterations and phase 2 from iteration 4 (their configs)
DEFAULT_MODELS, DEFAULT_PHASE2, DEFAULT_ITERS = ("sgbm", "ivf"), 4, 8
HELP = """**How to use.** Pick a bundled pair (gallery) or upload your own (left, right — the right may really be
smaller or grey —, optional GT disparity and calibration). Set the asymmetry of the right view (downsampling
factor k, colour, blur/noise/JPEG), tick models, press **Run**. SGBM appears first, then every network iteration
streams into the gallery (and into Rerun: its tab loads the viewer on demand). Click the left image to probe the
matching costs at a pixel (answered from the cached run, no re-run). The **severity sweep** tab plots EPE
against k for the ticked models."""
# WebGL renderer string of this browser: a software rasteriser makes the embedded Rerun viewer take the CPU
RENDERER_JS = """() => { try { const gl = document.createElement('canvas').getContext('webgl2')
  || document.createElement('canvas').getContext('webgl'); if (!gl) return '⚠️ this browser has no WebGL: \
the Rerun viewer cannot run here; download the .rrd and open it with `rerun`';
  const ext = gl.getExtension('WEBGL_debug_renderer_info');
  const r = ext ? gl.getParameter(ext.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER);
  return /swiftshader|llvmpipe|software|softpipe/i.test(r) ? '⚠️ this browser renders WebGL in software (' + r +
  '): the live viewer would slow this page down a lot — open it in its own tab, or use the downloaded .rrd' :
  'WebGL renderer: ' + r; } catch (e) { return ''; } }"""


@dataclass
class Page:
    """Every component the events read or write (layout-only containers are not kept)."""

    run_id: object
    page_id: object  # this page's id (set on load): its viser panel follows its own runs
    gallery_samples: object
    sample_name: object
    left_f: object
    right_f: object
    gt_f: object
    calib_f: object
    source: object
    factor: object
    color: object
    blur: object
    noise: object
    jpeg: object
    models: object
    iters: object
    phase2: object
    input_scale: object
    probe_text: object
    cases: object
    run_btn: object
    ckpt_model: object
    ckpt_file: object
    ckpt_status: object
    left_img: object
    pair_info: object
    status: object
    outputs: object
    metrics: object
    probe_md: object
    probe_plot: object
    files: object
    viewer_btn: object
    viewer_html: object
    viewer_links: object
    renderer_md: object
    viser_html: object  # the embedded viser view of this page (set on load; None with --no-viser)
    viser_links: object
    sweep_factors: object
    sweep_btn: object
    sweep_status: object
    sweep_plot: object
    sweep_table: object
    sweep_file: object


def _inputs_column(samples: list[Sample], first: Sample | None) -> dict:
    import gradio as gr

    c = {}
    with gr.Tab("bundled pairs"):
        c["gallery_samples"] = gr.Gallery(value=[(str(s.left), s.caption) for s in samples], columns=3, height=220,
                                          allow_preview=False, label="examples (click one)")
        c["sample_name"] = gr.Dropdown([s.name for s in samples], value=first.name if first else None,
                                       label="bundled pair")
    with gr.Tab("upload"):
        c["left_f"] = gr.File(label="left image (full quality)", type="filepath")
        c["right_f"] = gr.File(label="right image (may be smaller or grey)", type="filepath")
        c["gt_f"] = gr.File(label="GT disparity (optional: .npy / .pfm / KITTI .png)", type="filepath")
        c["calib_f"] = gr.File(label="calibration (optional: calib.json / Middlebury calib.txt)", type="filepath")
    c["source"] = gr.Radio([SOURCE_SAMPLE, SOURCE_UPLOAD], value=SOURCE_SAMPLE if samples else SOURCE_UPLOAD,
                           label="use")
    with gr.Group():
        c["factor"] = gr.Slider(1, 8, value=4, step=0.25, label="downsampling factor k of the right view")
        c["color"] = gr.Dropdown(list(COLOR_MODES), value="gray", label="colour of the right view")
        with gr.Row():
            c["blur"] = gr.Number(0, label="blur σ (px)", minimum=0)
            c["noise"] = gr.Number(0, label="noise σ (grey levels)", minimum=0)
            c["jpeg"] = gr.Number(0, label="JPEG quality (0 = off)", minimum=0, maximum=100, precision=0)
    c["models"] = gr.CheckboxGroup([(MODEL_LABELS[m], m) for m in MODEL_NAMES], value=list(DEFAULT_MODELS),
                                   label="models")
    with gr.Row():
        c["iters"] = gr.Slider(1, MAX_ITERS, value=DEFAULT_ITERS, step=1, label="iterations")
        c["phase2"] = gr.Slider(1, MAX_ITERS + 1, value=DEFAULT_PHASE2, step=1, label="IVF phase-2 start",
                                info="first iteration whose GRU1 cost feeds GRU2; above the iterations = never")
        c["input_scale"] = gr.Dropdown(list(INPUT_SCALES), value=OWN_SCALE, label="input scale",
                                       info="run every model on the pair resized by this factor (answers in the "
                                            "pair's pixels); 'own': each model's default (README \"Test-time "
                                            "input scale\")")
    with gr.Row():
        c["probe_text"] = gr.Textbox("", label="probe pixel x, y (or click the left image)", scale=2)
        c["cases"] = gr.Checkbox(True, label="cost cases (ideal / asym / degraded)", scale=1)
    c["run_btn"] = gr.Button("Run", variant="primary")
    with gr.Accordion("checkpoints", open=False):
        c["ckpt_model"] = gr.Dropdown([m for m in MODEL_NAMES if m != "sgbm"], value="ivf", label="model")
        c["ckpt_file"] = gr.File(label="checkpoint (.pt / .pth)", type="filepath")
        c["ckpt_status"] = gr.Markdown(label="checkpoint status")
    return c


def _results_column(first: Sample | None) -> dict:
    import gradio as gr
    import pandas as pd

    c = {}
    c["left_img"] = gr.Image(value=str(first.left) if first else None, type="filepath", interactive=False,
                             label="left view — click to probe a pixel", format="png")
    c["pair_info"] = gr.Markdown(label="pair")
    c["status"] = gr.Markdown("press **Run**", label="status")
    c["outputs"] = gr.Gallery(label="disparity, confidence and error of each model", columns=3, height="auto",
                              object_fit="contain", format="png")
    c["metrics"] = gr.Dataframe(value=pd.DataFrame(columns=list(METRIC_COLUMNS)), interactive=False,
                                label="metrics (EPE and median error px, D1 %, bad-3 %, seconds)")
    c["probe_md"] = gr.Markdown(label="probe")
    c["probe_plot"] = gr.Plot(label="cost distribution at the probe (softmax over disparity)")
    with gr.Accordion("downloads: disparity PFM / 16-bit PNG, confidence PNG, point cloud PLY, the run's .rrd",
                      open=False):
        c["files"] = gr.File(label="files of the last run", file_count="multiple", interactive=False)
    return c


def _rerun_tab(url: str | None) -> dict:
    """The Rerun viewer: loaded only when its button is pressed (it needs the browser's GPU), with a link to its
    own tab."""
    import gradio as gr

    c = {"viewer_btn": None, "viewer_html": None, "viewer_links": None, "renderer_md": None}
    if not url:
        gr.Markdown("the Rerun viewer is not embedded (started with --spawn, --connect or --no-rerun); every run "
                    "is still saved as an .rrd in the downloads")
        return c
    c["renderer_md"] = gr.Markdown()
    c["viewer_btn"] = gr.Button("load the Rerun viewer here (it needs the browser's GPU)")
    c["viewer_html"] = gr.HTML()
    c["viewer_links"] = gr.Markdown(f"[open the live viewer in its own tab]({url})", label="viewer links")
    return c


def _viser_tab(url: str | None) -> dict:
    """The viser view, embedded when the page loads (its address carries the page's id)."""
    import gradio as gr

    if not url:
        gr.Markdown("viser is off (--no-viser)")
        return {"viser_html": None, "viser_links": None}
    return {"viser_html": gr.HTML(), "viser_links": gr.Markdown()}


def viser_embed(url: str, page_id: str, height: int = 700) -> tuple[str, str]:
    """(iframe, link) of this page's viser view."""
    from app.viser_view import page_url

    src = page_url(url, page_id)
    return (f'<iframe src="{src}" style="width:100%;height:{height}px;border:0"></iframe>',
            f"[open the viser view in its own tab]({src}) (it follows this page's runs)")


def _sweep_tab() -> dict:
    import gradio as gr

    c = {}
    with gr.Row():
        c["sweep_factors"] = gr.Textbox("1:8:1", label="factors k (list 1,2,4 or range start:stop:step)", scale=3)
        c["sweep_btn"] = gr.Button("Sweep k", scale=1)
    gr.Markdown("The sweep runs the ticked models at each k with the colour, blur, noise and JPEG set on the left "
                "(the same inputs as **Run**, so a Run at the same k gives the same EPE); it needs GT.")
    c["sweep_status"] = gr.Markdown(label="sweep status")
    c["sweep_plot"] = gr.Plot(label="EPE against k")
    c["sweep_table"] = gr.Dataframe(interactive=False, label="sweep rows")
    c["sweep_file"] = gr.File(label="sweep .rrd", interactive=False)
    return c


def build_page(samples: list[Sample], *, rerun_url: str | None, viser_url: str | None, notes: list[str]) -> Page:
    """The components of the explorer, laid out; call inside `with gr.Blocks():`."""
    import gradio as gr

    first = default_sample(samples)
    gr.Markdown("# IVF-AStereo explorer — asymmetric stereo matching")
    gr.Markdown(HELP)
    for note in notes:
        gr.Markdown(f"> {note}")
    c = {"run_id": gr.State(None), "page_id": gr.State(None)}
    with gr.Tab("explore"):
        with gr.Row():
            with gr.Column(scale=2, min_width=360):
                c.update(_inputs_column(samples, first))
            with gr.Column(scale=3, min_width=480):
                c.update(_results_column(first))
    with gr.Tab("Rerun (iterations, cost probe, 3D)"):
        c.update(_rerun_tab(rerun_url))
    with gr.Tab("3D point clouds (viser)"):
        c.update(_viser_tab(viser_url))
    with gr.Tab("severity sweep"):
        c.update(_sweep_tab())
    return Page(**c)
