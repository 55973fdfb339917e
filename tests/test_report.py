"""Run summaries, tables, report files and plots."""

import itertools
import json
import re

import cv2
import numpy as np
import pytest

from eval.run.report import (PATH_COLOUR, ablation_table, plot_per_category, plot_trajectories,
                         plot_value_layers, results_table, summarize, trajectory_sample,
                         write_report, write_summary)

PROTOCOL = {"name": "habitat", "success_distance": 0.1, "turn_angle_deg": 30.0, "max_steps": 500}
CONFIG = {"run": {"episodes": 5, "seed": 0}}


def _record(scene, ep, cat, success, spl, soft, dtg, steps, fallbacks=(), error=None):
    metrics = dict(success=success, spl=spl, soft_spl=soft, distance_to_goal=dtg, num_steps=steps,
                   path_length=None if error else 4.0, geodesic_distance=None if error else 3.0,
                   collisions=None if error else 1)
    return dict(episode_id=ep, scene_id=scene, object_category=cat, **metrics,
                stop_reason="error" if error else ("stop" if success else "max_steps"),
                error=error, fallbacks=list(fallbacks))


RECORDS = [
    _record("a", "1", "chair", 1.0, 0.5, 0.6, 0.05, 40),
    _record("a", "2", "bed", 0.0, 0.0, 0.2, 2.5, 500, ["frontier"]),
    _record("b", "1", "chair", 1.0, 0.8, 0.85, 0.0, 30, ["chat_parse", "frontier"]),
    _record("b", "2", "sofa", None, None, None, None, None, error="scene b: wall outside grid"),
    _record("c", "1", "toilet", 0.0, 0.0, 0.1, 4.0, 200),
]
OK = [r for r in RECORDS if r["error"] is None]


def _summary():
    return summarize(RECORDS, PROTOCOL, CONFIG, notes={"perception": "simulated foundation models"})


def test_summarize_means_match_numpy_and_skip_errors():
    s = _summary()
    for m in ("success", "spl", "soft_spl", "distance_to_goal"):
        assert s[m] == pytest.approx(np.mean([r[m] for r in OK]))
    assert s["mean_num_steps"] == pytest.approx(np.mean([r["num_steps"] for r in OK]))
    assert s["num_episodes"] == 4 and s["num_errors"] == 1
    assert s["errors"] == [{"scene_id": "b", "episode_id": "2",
                            "error": "scene b: wall outside grid"}]
    assert s["num_fallbacks"] == 3 and s["fallback_counts"] == {"chat_parse": 1, "frontier": 2}
    assert s["stop_reasons"] == {"error": 1, "max_steps": 2, "stop": 2}
    assert s["protocol"] == PROTOCOL and s["config"] == CONFIG
    assert s["notes"] == {"perception": "simulated foundation models"}
    json.dumps(s, allow_nan=False)  # plain JSON, no NaN


def test_per_category_sorted_and_correct():
    pc = _summary()["per_category"]
    assert list(pc) == ["bed", "chair", "toilet"]  # sofa's only episode failed
    chair = [r for r in OK if r["object_category"] == "chair"]
    assert pc["chair"]["num_episodes"] == 2
    for m in ("success", "spl", "soft_spl", "distance_to_goal"):
        assert pc["chair"][m] == pytest.approx(np.mean([r[m] for r in chair]))
    assert pc["bed"]["success"] == 0.0 and pc["toilet"]["distance_to_goal"] == 4.0


def test_summary_does_not_depend_on_finishing_order():
    records = RECORDS + [_record("a", "3", "bed", None, None, None, None, None, error="bad goal")]
    reference = json.dumps(summarize(records, PROTOCOL, CONFIG))
    for perm in itertools.islice(itertools.permutations(records), 0, 720, 17):
        assert json.dumps(summarize(list(perm), PROTOCOL, CONFIG)) == reference
    assert [e["episode_id"] for e in json.loads(reference)["errors"]] == ["3", "2"]  # a/3, b/2


def test_summary_of_only_errors_has_null_metrics():
    s = summarize([RECORDS[3]], PROTOCOL, CONFIG)
    assert s["success"] is None and s["spl"] is None and s["mean_num_steps"] is None
    assert s["num_episodes"] == 0 and s["per_category"] == {}
    assert "-" in results_table(s)


def test_results_table_contains_the_numbers():
    table = results_table(_summary())
    lines = table.splitlines()
    assert "SR (%)" in lines[0] and "Soft-SPL (%)" in lines[0] and "DTG (m)" in lines[0]
    overall = next(line for line in lines if line.startswith("all"))
    # SR 2/4, SPL (0.5 + 0.8) / 4, Soft-SPL 1.75 / 4, DTG 6.55 / 4
    assert overall.split() == ["all", "50.0", "32.5", "43.8", "1.64", "4"]
    chair = next(line for line in lines if line.strip().startswith("chair"))
    assert chair.split() == ["chair", "100.0", "65.0", "72.5", "0.03", "2"]
    assert len({len(line) for line in lines[:-1]}) == 1  # fixed width
    assert "errors: 1" in lines[-1]


def test_write_summary_round_trips(tmp_path):
    path = write_summary(tmp_path / "run", _summary())
    assert path.name == "summary.json" and json.loads(path.read_text()) == _summary()


def test_report_links_existing_plots_relatively(tmp_path):
    out = tmp_path / "run"
    s = _summary()
    bars = plot_per_category(out / "plots" / "per_category.png", s)
    report = write_report(out, s, {"per category": str(bars),
                                   "value map": str(out / "plots" / "never_made.png")})
    text = report.read_text()
    links = re.findall(r"!\[([^\]]*)\]\(([^)]+)\)", text)
    assert links == [("per category", "plots/per_category.png")]
    assert all((out / link).exists() for _, link in links)
    assert "value map: not written" in text
    for field, value in PROTOCOL.items():  # every protocol field
        assert f"| {field} | {value} |" in text
    assert "| 50.0 | 32.5 | 43.8 | 1.64 | 4 |" in text
    assert "scene b: wall outside grid" in text and "| frontier | 2 |" in text
    assert "simulated foundation models" in text


def _png(path):
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None, f"{path} is not a readable image"
    return image[..., ::-1]  # RGB


def _hex_rgb(colour):
    return np.array([int(colour[k:k + 2], 16) for k in (1, 3, 5)])


def test_trajectory_plot_draws_the_path_in_world_coordinates(tmp_path):
    """A horizontal path in the upper quarter of a plain map lands there in the PNG (+y up)."""
    H, W, cell, origin = 40, 80, 0.1, (-2.0, 1.0)
    ground = (30, 90, 30)
    topdown = np.tile(np.array(ground, np.uint8), (H, W, 1))
    y = origin[1] + 30.5 * cell  # grid row 30 of 40: image row 9 from the top
    xs = origin[0] + cell * np.linspace(10, 70, 20)
    sample = dict(topdown=topdown, origin=origin, cell_size=cell,
                  positions=np.stack([xs, np.full_like(xs, y)], 1).astype(np.float32),
                  goal_points=np.array([[origin[0] + 4.0, origin[1] + 1.0]], np.float32),
                  title="chair: success, SPL 0.62")
    image = _png(plot_trajectories(tmp_path / "traj.png", [sample]))
    assert image.shape[0] >= 200 and image.shape[1] >= 200
    is_map = np.all(image == ground, axis=-1)
    rows, cols = np.nonzero(is_map)
    top, bottom, left, right = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    assert (right - left) / (bottom - top) == pytest.approx(W / H, rel=0.05)  # equal aspect
    is_path = np.all(np.abs(image.astype(int) - _hex_rgb(PATH_COLOUR)) < 40, axis=-1)
    pr, pc = np.nonzero(is_path)
    assert len(pr) > 50
    assert np.median((pr - top) / (bottom - top)) == pytest.approx(9.5 / H, abs=0.03)
    span = ((pc.min() - left) / (right - left), (pc.max() - left) / (right - left))
    assert span[0] == pytest.approx(10.5 / W, abs=0.06) and span[1] == pytest.approx(70.5 / W,
                                                                                      abs=0.06)
    assert is_path[top:bottom, left:right].sum() == is_path.sum()  # drawn on the map only


def test_trajectory_plot_grid_of_scene_samples(tmp_path):
    from eval.world.scenes.procedural import generate_house

    scene = generate_house(1, num_rooms=3)
    free = np.argwhere(scene.navigable)
    pts = np.stack([scene.grid.origin[0] + (free[::400, 1] + 0.5) * scene.grid.cell_size,
                    scene.grid.origin[1] + (free[::400, 0] + 0.5) * scene.grid.cell_size], 1)
    sample = trajectory_sample(scene, pts[:10], pts[-3:], "bed: failure, SPL 0.00")
    assert sample["topdown"].shape[1] == sample["scale"] * scene.grid.shape[1]
    image = _png(plot_trajectories(tmp_path / "grid.png", [sample] * 5, columns=3))
    assert image.shape[1] > image.shape[0]  # 2 rows of 3 panels
    with pytest.raises(ValueError):
        plot_trajectories(tmp_path / "none.png", [])


def test_value_layer_plot(tmp_path):
    H, W = 30, 50
    yy, xx = np.mgrid[:H, :W]
    layer = np.exp(-((yy - 10) ** 2 + (xx - 35) ** 2) / 50.0).astype(np.float32)
    snapshot = dict(semantic=layer, directional=np.full((H, W), 0.5, np.float32),
                    traversability=np.ones((H, W), np.float32), total=0.5 * layer,
                    pose=(0.5, 0.5, 0.3), goal=(1.75, 0.5), origin=(0.0, 0.0), cell_size=0.05,
                    title="stage 3: explore")
    image = _png(plot_value_layers(tmp_path / "mvm.png", snapshot))
    assert image.shape[1] > 3 * image.shape[0] > 600  # four panels side by side
    # the goal star's red is drawn (not in viridis, not in white or black)
    red = np.all(np.abs(image.astype(int) - (230, 40, 40)) < 30, axis=-1)
    assert red.sum() > 20
    with pytest.raises(ValueError, match="shape"):
        plot_value_layers(tmp_path / "bad.png", dict(snapshot, total=layer[:-1]))


def test_per_category_plot(tmp_path):
    path = plot_per_category(tmp_path / "pc.png", _summary())
    assert path.stat().st_size > 5000
    image = _png(path)
    assert image.shape[0] >= 300 and image.shape[1] >= 400


def _run(sr, spl, soft=0.3, n=100):
    return {"success": sr, "spl": spl, "soft_spl": soft, "num_episodes": n}


def test_ablation_table_order_and_bold():
    results = {"oracle_perception": _run(0.70, 0.35), "full": _run(0.62, 0.38),
               "no_llm_rating": _run(0.55, 0.30), "no_sem_reproj": _run(0.50, 0.26)}
    lines = ablation_table(results).splitlines()
    assert lines[0] == "| Module | SR (%) | SPL (%) | Soft-SPL (%) | Episodes |"
    names = [line.split("|")[1].strip() for line in lines[2:]]
    assert names == ["w/o Sem. Re-proj.", "w/o LLM rating", "full MVP-Nav", "oracle perception"]
    assert lines[4] == "| full MVP-Nav | 62.0 | **38.0** | 30.0 | 100 |"
    assert lines[5] == "| oracle perception | **70.0** | 35.0 | 30.0 | 100 |"
    assert ablation_table({"full": _run(None, None, None, 0)}).splitlines()[2] == \
        "| full MVP-Nav | - | - | - | 0 |"
