"""`make demo`: the main job on small settings.

Renders both eye kinds with the tip at 2, 0.5 and 0.05 mm above the retina (frame and side
view for each, and one contact sheet per kind) under ``data/demo/``. Later stages append
their steps here as they land.
"""

from __future__ import annotations

import json
import os
import sys
import time

import cv2
import numpy as np

HEIGHTS_MM = (2.0, 0.5, 0.05)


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


def main() -> int:
    out_dir = os.path.abspath(os.environ.get("RETNAV_DEMO_DIR", "data/demo"))
    os.makedirs(out_dir, exist_ok=True)
    t0 = time.time()
    print(f"[demo] rendering both eye kinds at {HEIGHTS_MM} mm -> {out_dir}", flush=True)
    rows = render_heights(out_dir)
    for r in rows:
        print(
            f"  {os.path.basename(r['output']):28s} tip {r['tip_px'][0]:6.1f},{r['tip_px'][1]:6.1f}"
            f"  shadow gap {r.get('tip_shadow_gap_px', float('nan')):6.2f} px"
        )
    with open(os.path.join(out_dir, "render_summary.json"), "w") as fh:
        json.dump(rows, fh, indent=1)
    print(f"[demo] done in {time.time() - t0:.0f} s; pictures: {out_dir}/*_heights.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
