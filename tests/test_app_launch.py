"""The launched app, driven through gradio_client on free ports: streamed outputs arrive one by one, a bad upload
returns its message, the next call still works, every server binds 127.0.0.1, everything stops on close."""
from __future__ import annotations

import importlib.util
import socket
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gradio")
gradio_client = pytest.importorskip("gradio_client")
from gradio_client import handle_file  # noqa: E402
from gradio_client.exceptions import AppError  # noqa: E402

from app.cli import parse, start_app  # noqa: E402
from ivf.io import write_image  # noqa: E402

_spec = importlib.util.spec_from_file_location("_app_handler_fakes", Path(__file__).with_name("test_app_run.py"))
fakes = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fakes)

RUN_ARGS = dict(factor=2, color="gray", blur=0, noise=0, jpeg=0, iters=6, phase2=3, probe_text="", cases=True)


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.3)
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    root = tmp_path_factory.mktemp("app")
    scene = root / "samples" / "tiny_scene"
    scene.mkdir(parents=True)
    pair = fakes.tiny_pair()
    write_image(scene / "left.png", pair.left)
    write_image(scene / "right.png", pair.right)
    np.save(scene / "disp.npy", pair.gt)
    (root / "notes.txt").write_text("not an image")
    args = parse(["--port", "0", "--viser-port", "0", "--rerun-port", "0", "--rerun-web-port", "0",
                  "--samples", str(root / "samples"), "--out", str(root / "runs"), "--max-upload-mb", "2"])
    handle = start_app(args, session_kwargs={"model_factory": fakes.factory})
    handle.root = root
    try:
        yield handle
    finally:
        ports = [handle.hub.grpc_port, handle.hub.web_port, handle.viser.port]
        handle.close()
        time.sleep(0.5)
        assert not any(_listening(p) for p in ports), "a server kept listening after close()"


@pytest.mark.slow
def test_servers_bind_localhost(app):
    assert app.url.startswith("http://127.0.0.1:")
    assert app.hub.web_url.startswith("http://127.0.0.1:") and "127.0.0.1" in app.hub.grpc_url
    assert app.viser.url.startswith("http://127.0.0.1:")
    for port in (app.hub.grpc_port, app.hub.web_port, app.viser.port):
        assert _listening(port)


@pytest.mark.slow
def test_run_streams_then_bad_upload_errors_then_next_call_works(app):
    client = gradio_client.Client(app.url, verbose=False)
    job = client.submit("bundled pair", "tiny_scene", None, None, None, None, models=["sgbm", "ivf"],
                        api_name="/run", **RUN_ARGS)
    arrivals = []
    for out in job:
        arrivals.append((time.perf_counter(), out[0]))
    statuses = [s for _, s in arrivals]
    assert len(statuses) >= 5 and len(set(statuses)) == len(statuses)  # one by one, each a new step
    assert "done" not in statuses[0] and "done" in statuses[-1]  # (updates the run outpaced may be skipped)
    assert any("iteration" in s for s in statuses)
    final = job.outputs()[-1]
    assert [row[0] for row in final[2]["data"]] == ["sgbm", "ivf"]
    assert any(str(f).endswith(".rrd") for f in final[3])

    probe = client.predict("10, 5", api_name="/probe")  # answered from the cached run of this session
    assert "pixel (10, 5)" in probe[1] and "ivf" in probe[1]
    assert probe[2] is not None  # the plot (one panel per volume)

    sweep = client.predict("bundled pair", "tiny_scene", None, None, None, None, models=["sgbm", "ivf"],
                           sweep_factors="1,2", api_name="/sweep", **RUN_ARGS)
    assert "sweep done: 4 runs" in sweep[0] and sweep[1] is not None  # status, then the plot sent once
    assert [row[:2] for row in sweep[2]["data"]] == [[1.0, "sgbm"], [1.0, "ivf"], [2.0, "sgbm"], [2.0, "ivf"]]
    run_epe = [row[3] for row in final[2]["data"]]
    assert [row[4] for row in sweep[2]["data"][2:]] == run_epe  # k = 2 as in the Run: the same EPE

    with pytest.raises(AppError, match="not an image"):
        client.predict("my upload", "tiny_scene", handle_file(str(app.root / "notes.txt")),
                       handle_file(str(app.root / "notes.txt")), None, None, models=["sgbm"], api_name="/run",
                       **RUN_ARGS)
    with pytest.raises(AppError, match="select at least one model"):
        client.predict("bundled pair", "tiny_scene", None, None, None, None, models=[], api_name="/run", **RUN_ARGS)
    with pytest.raises(AppError, match="probe pixel"):
        client.predict("bundled pair", "tiny_scene", None, None, None, None, models=["sgbm"], api_name="/run",
                       **{**RUN_ARGS, "probe_text": "12"})

    again = client.predict("bundled pair", "tiny_scene", None, None, None, None, models=["sgbm"], api_name="/run",
                           **{**RUN_ARGS, "factor": 3})
    assert "done" in again[0]


@pytest.mark.slow
def test_upload_size_limit_is_enforced(app, tmp_path):
    big = tmp_path / "big.png"
    big.write_bytes(b"\0" * (3 * 2**20))
    client = gradio_client.Client(app.url, verbose=False)
    with pytest.raises(AppError, match=r"big.png is 3.0 MB; the limit is 2 MB .*--max-upload-mb"):
        client.predict("my upload", "tiny_scene", handle_file(str(big)), handle_file(str(big)), None, None,
                       models=["sgbm"], api_name="/run", **RUN_ARGS)


@pytest.mark.slow
def test_api_names_its_parameters_and_the_table_has_headers_before_a_run(app):
    client = gradio_client.Client(app.url, verbose=False)
    info = client.view_api(print_info=False, return_format="dict")["named_endpoints"]["/run"]
    names = [p["parameter_name"] for p in info["parameters"]]
    assert names[:8] == ["source", "sample_name", "left_f", "right_f", "gt_f", "calib_f", "factor", "color"]
    outputs = [r["label"] for r in info["returns"]]
    assert outputs[0] == "status" and not any(str(o).startswith("value_") for o in outputs), outputs
    config = app.demo.config
    metrics = next(c for c in config["components"] if c.get("props", {}).get("label", "").startswith("metrics"))
    assert metrics["props"]["value"]["headers"][:4] == ["model", "weights", "iters", "EPE"]


def test_run_and_sweep_draw_no_progress_overlay_and_the_page_gets_its_viser_view_on_load(app):
    """Gradio's animated progress overlay cost a software-rendering browser ~0.3 s of CPU before ivf's first
    iteration (README, app latency): Run and Sweep show their own status line instead."""
    deps = app.demo.config["dependencies"]
    by_api = {d.get("api_name"): d for d in deps}
    assert by_api["run"]["show_progress"] == "hidden" and by_api["sweep"]["show_progress"] == "hidden"
    comps = {c["id"]: c for c in app.demo.config["components"]}
    loads = [d for d in deps if any(t[1] == "load" for t in d["targets"])]
    outs = [comps[o]["type"] for d in loads for o in d["outputs"]]
    assert outs.count("state") == 1 and "html" in outs  # page_id and the viser iframe
