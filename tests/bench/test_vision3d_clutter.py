"""The clutter set of perception bench 3d: grown quads, seeds from the truth, the smoke run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip(
    "wheelchair_perception.drivers.synthetic.render", reason="drivers.synthetic is not importable"
)

from wheelchair_perception.bench import vision3d_clutter as bc


def test_grow_quad_adds_30_percent_on_each_side() -> None:
    q = np.array([[10, 20], [110, 20], [110, 70], [10, 70]], np.float64)
    g = bc.grow_quad(q)
    np.testing.assert_allclose(g, [[-20, 5], [140, 5], [140, 85], [-20, 85]])


def test_seeds_lie_on_the_object() -> None:
    from wheelchair_perception.drivers.synthetic.clutter import clutter_scene
    from wheelchair_perception.drivers.synthetic.render import Renderer

    sc = clutter_scene("cabinet", 1.5, 10.0, seed=5)
    res = Renderer(sc, noise=None).render((0.0, 0.0, 0.0))
    gt = res.object("cabinet")
    assert gt is not None
    seeds = bc.seeds_from_truth(res.color, res.instance_ids, gt.instance_id, None)
    assert seeds.shape[0] >= 20 and seeds.shape[1] == 2
    uv = np.rint(seeds).astype(int)
    assert np.all(res.instance_ids[uv[:, 1], uv[:, 0]] == gt.instance_id)


def test_clutter_sweep_smoke(tmp_path: Path) -> None:
    from wheelchair_perception.bench.vision3d import main

    md = tmp_path / "RESULTS.md"
    md.write_text("# R\n\n<!-- BEGIN 3D -->\nkeep the 3D tables\n<!-- END 3D -->\n\nafter\n")
    out = tmp_path / "b"
    assert main(["--out", str(out), "--quick", "--sweeps", "clutter", "--results-md", str(md)]) == 0
    data = json.loads((out / "bench_3d.json").read_text())
    rows = data["clutter_rows"]
    assert {(r["clutter"], r["quad"]) for r in rows} == {
        (c, q) for c in (True, False) for q in ("gt", "grown30")
    }
    assert all(r["n_seeds"] > 0 for r in rows) and any(r.get("errors") for r in rows)
    groups = data["summary"]["clutter"]["groups"]
    assert "clutter|grown30|0.8-1.5m|all" in groups and "plain|gt|1.5-3m|in_view" in groups
    assert (out / "results_3d_time_vs_area.png").exists()
    text = md.read_text()
    # A clutter-only run leaves the other 3D tables alone and writes its own block after them.
    assert "keep the 3D tables" in text and text.rstrip().endswith("after")
    assert text.index("<!-- END 3D -->") < text.index(bc.BEGIN) < text.index("after")
    assert "### In clutter: objects before shelves" in text and "| clutter | grown 30 % |" in text
