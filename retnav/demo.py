"""`make demo`: the main job on small settings.

Renders both eye kinds with the tip at 2, 0.5 and 0.05 mm above the retina (frame and side
view for each, and one contact sheet per kind) under ``data/demo/``. Later stages append
their steps here as they land.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time

import cv2
import numpy as np

HEIGHTS_MM = (2.0, 0.5, 0.05)
# The open-sky CPU recipe's input (Makefile PREP_OPEN_SKY, configs/experiment/cpu_small.yaml):
# the cache's views and the network's must agree (tests/model/test_model_config.py).
DEMO_PREPARE = ("prepare.input=fovea", "prepare.image_size=64",
                "prepare.fovea_factors=[1,2,4,8]", "prepare.fovea_align=light",
                "prepare.fovea_tip_factors=[1,2]", "prepare.far_stride=2",
                "prepare.cross_goals=1")
DEMO_MODEL = ("model.input_size=64", "model.fovea_factors=[1,2,4,8]",
              "model.fovea_align=light", "model.fovea_tip_factors=[1,2]",
              "model.light_cond=true")

logger = logging.getLogger(__name__)


def render_heights(out_dir: str, seed: int = 3) -> list[dict]:
    """Render both eye kinds at :data:`HEIGHTS_MM`; returns the per-frame summaries."""
    from retnav.cli import render_frame
    from retnav.configs import load
    from retnav.sim.render import write_png

    rows = []
    for kind in ("open_sky", "intact"):
        sheet = []
        for h in HEIGHTS_MM:
            path = os.path.join(out_dir, f"{kind}_{h:.2f}mm.png")
            app = load(
                "render",
                [
                    f"eye={kind}",
                    f"eye.seed={seed}",
                    f"tip.clearance_mm={h}",
                    "tip.x_mm=0.4",
                    "tip.y_mm=-0.3",
                    f"output={path}",
                ],
            )
            row = render_frame(app)
            rows.append(row)
            img = cv2.cvtColor(cv2.imread(path), cv2.COLOR_BGR2RGB)
            label = f"{kind}  {h:.2f} mm  gap {row.get('tip_shadow_gap_px', float('nan')):.1f} px"
            cv2.putText(
                img, label, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA
            )
            sheet.append(img)
        write_png(os.path.join(out_dir, f"{kind}_heights.png"), np.hstack(sheet))
    return rows


def _step(title: str) -> float:
    logger.info("%s", title)
    return time.time()


def navigation_line(kind: str, s: dict) -> str:
    """One result line of a navigation summary: reached (the controller's belief) beside
    landed and the final clearance (the world's truth), errors in mm."""
    def mm(v: float | None) -> str:
        return "nan" if v is None else f"{v:.3f}"

    return (f"{kind}: {s['reached']}/{s['n_goals']} reached, {s['landed']}/{s['n_goals']} "
            f"landed, {s['hits']} hits, mean X/Y error {mm(s['mean_x_error_mm'])}/"
            f"{mm(s['mean_y_error_mm'])} mm, final clearance mean "
            f"{mm(s['final_clearance_mean_mm'])} / min {mm(s['final_clearance_min_mm'])} mm")


def run_chain(out_dir: str, train_minutes: float = 3.0, n_goals: int = 3) -> dict:
    """The whole chain on small settings: collect, prepare, train, export, evaluate, navigate.

    Returns the paths of what it wrote (also printed at the end).
    """
    from retnav.cli import run_collect
    from retnav.configs import load
    from retnav.nav.runner import run_protocol
    from retnav.pipelines import train_export_evaluate as run_train

    paths: dict = {}
    t = _step("collecting 2 open-sky eyes x 10 straight-line trajectories to MCAP, then the "
              "training cache")
    rec = os.path.join(out_dir, "recordings")
    app = load("collect", ["eye=open_sky", "eye.seed=100", "collect.num_eyes=2",
                           "collect.trajectories_per_eye=10", f"output_dir={rec}", "stage=all",
                           "collect.workers=2", *DEMO_PREPARE])
    got = run_collect(app)
    paths["recordings"] = os.path.join(rec, "open_sky")
    paths["cache"] = got["cache"]
    logger.info("%d samples in %.0f s", got["n_samples"], time.time() - t)

    t = _step(f"training the fovea ResNet-18 for about {train_minutes:g} min, exporting it and "
              "evaluating it by distance group")
    run_dir = os.path.join(out_dir, "run")
    tr = load("train", [f"data.cache_dir={got['cache']}", f"output_dir={run_dir}",
                        "model=resnet18_fovea", "model.schedule=time_cosine", *DEMO_MODEL,
                        "trainer.max_epochs=1000", f"max_time_min={train_minutes}",
                        "data.batch_size=32", "trainer.log_every_n_steps=10",
                        "checkpoint_every_n_steps=50", "eval_max_samples=400",
                        "model.lr=0.002", "model.label_sigma_bins=2.0",
                        "trainer.precision=auto"])
    summary = run_train(tr)
    paths["artifact"] = summary["artifact"]
    paths["evaluation"] = summary["evaluation"]["report"]
    logger.info("trained %s epochs in %.0f s", summary["epochs"], time.time() - t)

    for kind, extra in (("network", [f"predictor.path={summary['artifact']}"]), ("oracle", [])):
        t = _step(f"navigating protocol open_sky_cc to {n_goals} goals with the {kind} predictor")
        nav_dir = os.path.join(out_dir, f"navigate_{kind}")
        nav = load("navigate", ["protocol=open_sky_cc", f"predictor={kind}", *extra,
                                f"protocol.n_goals={n_goals}", "eye.seed=100",
                                f"output_dir={nav_dir}", "protocol.record=true",
                                "protocol.record_every=3"])
        s = run_protocol(nav)
        paths[f"navigate_{kind}"] = os.path.join(nav_dir, "report.md")
        print(f"[demo] {navigation_line(kind, s)} ({time.time() - t:.0f} s)", flush=True)
    return paths


def main() -> int:
    if not logging.getLogger().handlers:  # run as a script: progress at INFO on stderr
        logging.basicConfig(level=logging.INFO, format="[%(name)s] %(message)s")
    out_dir = os.environ.get("RETNAV_DEMO_DIR", os.path.join("data", "demo"))
    os.makedirs(out_dir, exist_ok=True)
    t0 = time.time()
    logger.info("rendering both eye kinds at %s mm -> %s", HEIGHTS_MM, out_dir)
    rows = render_heights(out_dir)
    for r in rows:
        print(
            f"  {os.path.basename(r['output']):28s} tip {r['tip_px'][0]:6.1f},{r['tip_px'][1]:6.1f}"
            f"  shadow gap {r.get('tip_shadow_gap_px', float('nan')):6.2f} px"
        )
    with open(os.path.join(out_dir, "render_summary.json"), "w") as fh:
        json.dump(rows, fh, indent=1)
    minutes = float(os.environ.get("RETNAV_DEMO_TRAIN_MIN", "3"))
    paths = run_chain(out_dir, train_minutes=minutes)
    print(f"\n[demo] done in {time.time() - t0:.0f} s. Where to look:")
    print(f"  pictures of the eyes     {out_dir}/*_heights.png")
    print(f"  recordings (Foxglove)    {paths['recordings']}/*.mcap")
    print(f"  evaluation report        {paths['evaluation']}")
    print(f"  navigation, network      {paths['navigate_network']}")
    print(f"  navigation, oracle       {paths['navigate_oracle']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
