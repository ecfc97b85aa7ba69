"""`dfc report`: figures + data files, the full report and the README's headline section, Pareto
dominance, policy maps."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import typer
from typer.testing import CliRunner

from dfc_ros import checkpoint
from dfc_ros.eval import aoi_entropy, pareto, policy_maps, reference
from dfc_ros.eval.commands import register
from dfc_ros.eval.report import (
    MARK_END,
    MARK_START,
    ResultsError,
    headline_rows,
    headline_table,
    load_results,
    make_report,
    replace_section,
    target_rows,
    targets_markdown,
)

torch.set_num_threads(1)

FIGURES = ("performance", "rmsd", "levels")


def _row(scheme, bits_pf, length, psnr, mse, level=None, beta=None, robot="robust", bits=None, models=None):
    hist = [0.0] * 7
    lo = int(np.floor(bits_pf))
    frac = bits_pf - lo
    hist[lo] += 1 - frac
    if frac:
        hist[lo + 1] += frac
    cfg = {"episodes": 5, "seed": 10_000, "observer": "", "static_bits": bits if bits else -1,
           "robot": "", "vqvae": "", "estimator": "", "psnr": True, "threads": 1}
    if models:
        cfg.update(robot=str(models["robot"]), vqvae=str(models["vqvae"]))
        if level in ("A", "C"):
            cfg["observer"] = str(models[f"observer_{level}"])
    row = {"scheme": scheme, "level": level, "beta": beta, "robot": robot}
    if bits is not None:
        row["bits"] = bits
    row.update({"episodes": 5, "seed": 10_000, "mean_episode_length": length, "sem_episode_length": length / 20,
                "avg_bits_per_feature": bits_pf, "avg_bits_per_step": 8 * bits_pf, "psnr_db": psnr, "state_mse": mse,
                "rmsd_angle": 0.02 + 0.01 / (1 + bits_pf), "rmsd_position": 0.3 - 0.02 * bits_pf,
                "level_histogram": hist, "eval_seconds": 0.1, "config": cfg})
    return row


def synthetic_results(path: Path, models: dict | None = None) -> Path:
    rows = []
    for beta, b, length, psnr, mse in ((2.0, 1.2, 90, 27.5, 0.09), (1.0, 2.0, 150, 29.5, 0.05),
                                       (0.3, 3.5, 260, 31.5, 0.04)):
        rows.append(_row("dynamic-A", b, length, psnr, mse, "A", beta, models=models))
    for beta, b, length, psnr, mse in ((0.01, 1.1, 100, 24.0, 0.06), (0.001, 3.0, 300, 26.0, 0.03)):
        rows.append(_row("dynamic-B", b, length, psnr, mse, "B", beta, models=models))
    for beta, b, length, psnr, mse in ((0.15, 0.8, 250, 22.0, 0.1), (0.05, 1.6, 420, 24.0, 0.07),
                                       (0.01, 3.2, 495, 26.0, 0.05)):
        rows.append(_row("dynamic-C", b, length, psnr, mse, "C", beta, models=models))
    for robot, scale in (("robust", 1.0), ("paper", 0.8)):
        for bits in range(1, 7):
            rows.append(_row("static", float(bits), min(500.0, scale * 80 * bits), 20 + 2 * bits, 0.2 / bits,
                             robot=robot, bits=bits, models=models))
    for scheme, sent in (("action", 1.0), ("action-on-change", 0.3)):  # Level C's lower bound
        row = _row(scheme, sent / 8, 500.0, None, None)
        row.update(avg_bits_per_step=sent, level_histogram=None, sent_fraction=sent, cdr_bytes_per_step=48.0 * sent)
        rows.append(row)
    data = {"preset": "synthetic", "seed": 3, "stage_seconds": {"eval": 12.0, "total": 12.0},
            "vqvae": {"psnr_db_6bit": 32.0}, "results": rows}
    path.write_text(json.dumps(data, indent=1))
    return path


def tiny_models(d: Path) -> dict:
    from dfc_ros.agents.observer import Observer, ObserverSpec
    from dfc_ros.agents.robot import Robot, RobotSpec
    from dfc_ros.codec.vqvae import VQVAE

    torch.manual_seed(0)
    paths = {"vqvae": d / "vqvae", "robot": d / "robot_robust", "observer_A": d / "observer_A",
             "observer_C": d / "observer_C"}
    checkpoint.save(VQVAE(), paths["vqvae"], {})
    robot = Robot(RobotSpec("robust"))
    checkpoint.save(robot, paths["robot"], robot.spec)
    for lvl in ("A", "C"):
        obs = Observer(ObserverSpec(lvl, 0.1))
        checkpoint.save(obs, paths[f"observer_{lvl}"], obs.spec)
    return paths


README = "# Project\n\nintro text\n\n" + MARK_START + "\nold stuff\n" + MARK_END + "\n\n## After\n\nkept\n"


# --------------------------------------------------------------------------- report


def test_make_report_writes_every_figure_the_report_and_the_readme_headline(tmp_path: Path):
    results = synthetic_results(tmp_path / "eval.json")
    readme = tmp_path / "README.md"
    readme.write_text(README)
    out = tmp_path / "results"
    lines: list[str] = []
    summary = make_report(results, out, readme, maps=False, echo=lines.append)
    for name in FIGURES:
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert len((out / f"{name}.csv").read_text().splitlines()) > 1, name
        meta = json.loads((out / f"{name}.json").read_text())
        assert meta["episodes"] == [5] and meta["eval_seeds"] == [10_000] and meta["train_seed"] == 3
    for f in ("table.md", "table.csv", "pareto.txt", "pareto.json", "README-section.md", "report.json", "REPORT.md"):
        assert (out / f).is_file(), f

    # the full report: every figure (linked from beside it), the full table, the Pareto statements
    report = (out / "REPORT.md").read_text()
    assert report.startswith("# Results\n\nGenerated by `dfc report` from `eval.json`")
    assert "5 episodes per point (episode seed 10000)" in report
    assert "(performance.png)" in report and "(levels.png)" in report and "(rmsd.png)" in report
    assert "(results/performance.png)" not in report
    assert "| dynamic-C | C | 0.15 | robust | 0.800 | 6.40 | 38.4 |" in report  # CDR B/step from its histogram
    assert "| static | – | 6-bit | paper | 6.000 | 48.00 | 52.0 |" in report
    assert "| action-on-change | – | – | robust | 0.037 | 0.30 | 14.4 | 500.0 ± 25.0 |" in report
    # Level C's lower bound against the learnt observers, computed: dynamic-C beta 0.15 is the only
    # one at <= 1.5 bits/feature and the cheapest: 0.8 / 0.0375 = 21.3x the bits, 250 steps shorter
    assert "## Level C's lower bound: sending the action (computed)" in report
    assert ("only when the action changes: 500.0 ± 25.0 steps at 0.037 bits/feature, 14.4 CDR B/step, "
            "a message on 30.0 % of steps") in report
    assert ("the longest-balancing one at <= 1.5 bits/feature, dynamic-C beta 0.15, 250.0 ± 12.5 steps at "
            "0.800 bits/feature, 38.4 CDR B/step: 21.3x the bits per feature of action-on-change, episodes "
            "250.0 steps shorter.") in report
    assert summary["action_bound"]["best_within_budget"]["bits_ratio"] == pytest.approx(0.8 / 0.0375)
    assert "dynamic-C Pareto-dominates static (robot_paper) on (bits/feature, episode length): yes, 6 of 6" in report
    assert "## The paper's Pareto claims vs our numbers" in report
    assert any(ln.startswith("Level C: dynamic-C Pareto-dominates") for ln in lines)
    assert summary["report"] == str(out / "REPORT.md")

    # the README: only the headline part, between the markers, the rest kept
    text = readme.read_text()
    assert text.startswith("# Project\n\nintro text\n\n" + MARK_START)
    assert text.endswith(MARK_END + "\n\n## After\n\nkept\n")
    assert "old stuff" not in text
    section = text[text.index(MARK_START):text.index(MARK_END)]
    assert (out / "README-section.md").read_text() in text
    assert "5 episodes per point (episode seed 10000)" in section
    assert "(results/performance.png)" in section and "[results/REPORT.md](results/REPORT.md)" in section
    assert "(results/levels.png)" not in section  # the other figures are in the report only
    assert "| dynamic-C | C | 0.15 |" not in section and "Pareto-dominates" not in section
    # the levels table: A and C of the synthetic rows at their budgets (3 and 1.5 bits/feature)
    assert ("| A: PSNR (higher is better) | <= 3 b | 29.50 dB at 2.00 b (150.0 steps, dynamic-A beta 1) | – "
            "| 32.00 dB at 6.00 b (480.0 steps) | 30.76 dB at 2.53 b | 32.65 dB at 6.00 b |") in section
    assert ("| C: episode length (higher is better) | <= 1.5 b | 250.0 steps at 0.80 b (dynamic-C beta 0.15) |"
            in section)
    assert len(section) < 3000
    # the authors' points are in the data behind the performance figure, labelled as theirs
    perf = (out / "performance.csv").read_text()
    assert reference.SOURCE in perf and "ours" in perf
    assert summary["figures"]["policy_maps"] is None
    # the reconstructions figure (the shipped VQ-VAE by default) and the Level A limit from its results file
    assert (out / "reconstructions.png").is_file() and "(reconstructions.png)" in report
    limit = json.loads((out / "performance.json").read_text())["level_a_limit"]
    assert limit["file"].endswith("level_a_limit.json") and [p[0] for p in limit["points"]] == [1, 2, 3, 4, 5, 6]

    # idempotent: a second run leaves the README and the report byte for byte as they were
    first, first_report = readme.read_bytes(), (out / "REPORT.md").read_bytes()
    summary2 = make_report(results, out, readme, maps=False, echo=None)
    assert readme.read_bytes() == first and (out / "REPORT.md").read_bytes() == first_report
    assert summary2["readme_changed"] is False


def test_headline_picks_the_best_point_within_each_levels_budget():
    def row(scheme, bits_pf, length, psnr=None, mse=None, robot="robust", beta=None, **kw):
        return {"scheme": scheme, "robot": robot, "beta": beta, "avg_bits_per_feature": bits_pf,
                "mean_episode_length": length, "psnr_db": psnr, "state_mse": mse, **kw}

    rows = [
        row("dynamic-C", 1.0, 480.0, beta=0.1), row("dynamic-C", 2.0, 500.0, beta=0.01),  # 2 b: over budget
        row("dynamic-C-replica", 0.8, 498.0, beta=0.05), row("dynamic-C-replica", 0.4, 490.0, beta=0.1),
        row("dynamic-C-replica", 0.5, 499.0, robot="paper"),  # not the robust robot: left out
        row("dynamic-jpeg", 0.2, 500.0, level="C"),  # another scheme, not a Level C observer recipe
        row("static", 6.0, 500.0, psnr=24.5, mse=0.0016, bits=6), row("static", 6.0, 450.0, robot="paper", bits=6),
        row("static", 1.0, 470.0, psnr=20.0, mse=0.007, bits=1),
        row("dynamic-B", 3.0, 500.0, mse=0.002, beta=0.001), row("dynamic-B", 5.0, 500.0, mse=0.001, beta=0.0001),
        row("dynamic-B-estimate", 2.2, 500.0, mse=0.0007, beta=0.0001),
        row("dynamic-A-distortion", 1.2, 428.0, psnr=24.0, beta=1.0),
    ]
    h = {x["level"]: x for x in headline_rows(rows)}
    assert h["C"]["budget"] == 1.5
    assert h["C"]["paper_observer"] == {"bits": 1.0, "value": 480.0, "scheme": "dynamic-C", "beta": 0.1,
                                        "episode_length": 480.0}
    assert h["C"]["our_observer"]["value"] == 498.0 and h["C"]["our_observer"]["beta"] == 0.05
    assert h["C"]["static6"]["value"] == 500.0  # the robust robot's static 6-bit, not the paper robot's
    assert h["C"]["their_dynamic"] == {"bits": 1.18, "value": 303.0}  # (1.51, 328.0) is over the budget
    assert h["C"]["their_static6"] == {"bits": 6.0, "value": 492.2}
    assert h["B"]["paper_observer"]["value"] == 0.002  # lower is better, within 3 bits
    assert h["B"]["our_observer"]["scheme"] == "dynamic-B-estimate"
    assert h["B"]["static6"]["value"] == 0.0016 and h["B"]["their_static6"]["value"] == 0.0121
    assert h["A"]["paper_observer"] is None and h["A"]["our_observer"]["value"] == 24.0
    table = headline_table(list(h.values()))
    assert ("| A: PSNR (higher is better) | <= 3 b | – | "
            "24.00 dB at 1.20 b (428.0 steps, dynamic-A-distortion beta 1) |") in table
    assert "| B: state MSE (lower is better) | <= 3 b | 0.002 at 3.00 b (dynamic-B beta 0.001) |" in table
    assert len(table.splitlines()) == 2 + 3


def test_targets_take_the_best_dynamic_point_within_the_budget_against_the_bar():
    def row(scheme, bits_pf, length, psnr=None, mse=None, adapted=None, robot="robust", beta=None, **kw):
        return {"scheme": scheme, "robot": robot, "beta": beta, "avg_bits_per_feature": bits_pf,
                "mean_episode_length": length, "psnr_db": psnr, "state_mse": mse, "state_mse_adapted": adapted, **kw}

    rows = [
        row("dynamic-C-replica", 0.43, 494.9, beta=0.2), row("dynamic-C-replica", 0.53, 500.0, beta=0.1),
        row("dynamic-C-replica", 0.2, 400.0, beta=0.4), row("dynamic-C-replica", 0.1, 500.0, robot="paper"),
        row("static", 6.0, 500.0, psnr=37.6, mse=0.001, adapted=0.00037, bits=6),
        row("static", 6.0, 480.0, psnr=30.0, robot="paper", bits=6),
        row("dynamic-A", 1.5, 100.0, psnr=36.0, beta=1.0), row("dynamic-A-distortion", 1.9, 500.0, psnr=37.2, beta=0.3),
        row("dynamic-A", 2.5, 500.0, psnr=37.5, beta=0.1),
        row("dynamic-B", 1.8, 500.0, mse=0.002, adapted=0.0004, beta=0.001),
        row("dynamic-B-estimate", 1.5, 500.0, mse=0.0003, beta=0.0001),  # no adapted estimator: not a candidate
        row("dynamic-B", 3.0, 500.0, mse=0.001, adapted=0.00035, beta=0.0001),
    ]
    t = {x["level"]: x for x in target_rows(rows)}
    assert t["C"]["bar"] == 495.0 and t["C"]["best"]["value"] == 400.0 and t["C"]["met"] is False
    assert t["C"]["cheapest"]["beta"] == 0.1  # the paper robot's 500 at 0.1 bits does not count
    assert t["A"]["bar"] == pytest.approx(37.1) and t["A"]["best"]["scheme"] == "dynamic-A-distortion"
    assert t["A"]["met"] is True and t["A"]["cheapest"]["bits"] == 1.9
    assert t["B"]["metric"] == "state_mse_adapted" and t["B"]["bar"] == 0.00037
    assert t["B"]["best"]["value"] == 0.0004 and t["B"]["met"] is False and t["B"]["cheapest"]["bits"] == 3.0
    table = targets_markdown(list(t.values()))
    assert "| C | >= 495 steps at <= 0.25 bits/feature | 495.0 steps | 400.0 steps at 0.20 b" in table
    assert "| **no** |" in table and "| yes |" in table
    assert target_rows([])[0]["met"] is None  # no rows: nothing to judge
    over = target_rows([r for r in rows if r["beta"] != 0.4])[0]  # no Level C observer within 0.25 bits
    assert over["best"] is None and over["met"] is False and over["cheapest"]["bits"] == 0.53


def test_readme_markers_are_appended_when_missing(tmp_path: Path):
    readme = tmp_path / "README.md"
    readme.write_text("# Title\nno markers here")
    assert replace_section(readme, "hello\n")
    text = readme.read_text()
    assert text == f"# Title\nno markers here\n\n{MARK_START}\nhello\n{MARK_END}\n"
    assert not replace_section(readme, "hello\n")
    assert replace_section(readme, "bye")
    assert readme.read_text() == f"# Title\nno markers here\n\n{MARK_START}\nbye\n{MARK_END}\n"
    fresh = tmp_path / "new" / "README.md"
    replace_section(fresh, "x")
    assert fresh.read_text() == f"{MARK_START}\nx\n{MARK_END}\n"


def test_unbalanced_markers_are_an_error(tmp_path: Path):
    readme = tmp_path / "README.md"
    readme.write_text(f"a\n{MARK_START}\nb\n")
    with pytest.raises(ResultsError, match="unbalanced"):
        replace_section(readme, "x")


def test_bad_results_files(tmp_path: Path):
    with pytest.raises(ResultsError, match="not found"):
        load_results(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ResultsError, match="not valid JSON"):
        load_results(bad)
    bad.write_text(json.dumps({"results": [{"scheme": "static"}]}))
    with pytest.raises(ResultsError, match="avg_bits_per_feature"):
        load_results(bad)
    bad.write_text(json.dumps({"preset": "x"}))
    with pytest.raises(ResultsError, match="no 'results' list"):
        load_results(bad)


def test_cli_report(tmp_path: Path):
    app = typer.Typer()
    register(app)
    app.command("noop")(lambda: None)  # keep `report` a named subcommand
    runner = CliRunner()
    r = runner.invoke(app, ["report", "--results", str(tmp_path / "missing.json")])
    assert r.exit_code == 2
    assert "results file not found" in r.output and len(r.output.strip().splitlines()) == 1
    results = synthetic_results(tmp_path / "eval.json")
    readme = tmp_path / "README.md"
    r = runner.invoke(app, ["report", "--results", str(results), "--out", str(tmp_path / "res"),
                            "--readme", str(readme), "--quick", "--no-maps"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "res" / "performance.png").is_file()
    assert MARK_START in readme.read_text() and "(res/REPORT.md)" in readme.read_text()
    assert (tmp_path / "res" / "REPORT.md").is_file()


# --------------------------------------------------------------------------- Pareto


def test_point_dominance_follows_the_papers_definition():
    mm = ("min", "max")
    assert pareto.dominates((1, 10), (2, 10), mm)  # fewer bits, same metric
    assert pareto.dominates((1, 11), (1, 10), mm)
    assert not pareto.dominates((1, 10), (1, 10), mm)  # equal: not strictly better anywhere
    assert not pareto.dominates((1, 9), (2, 10), mm)  # a trade-off
    assert pareto.dominates((1, 0.1), (2, 0.2), ("min", "min"))  # MSE: lower is better
    assert not pareto.dominates((1, 0.3), (2, 0.2), ("min", "min"))


def test_scheme_dominance_dominating_and_crossing_curves():
    mm = ("min", "max")
    better = [(1, 300), (2, 420), (3, 490)]
    worse = [(1, 100), (2, 300), (3, 400), (4, 450)]
    d = {x.x + ">" + x.y: x for x in pareto.compare({"better": better, "worse": worse}, mm, ("bits", "len"), "C")}
    assert d["better>worse"].holds and d["better>worse"].dominated == 4 and d["better>worse"].total == 4
    assert not d["worse>better"].holds and d["worse>better"].dominated == 0
    # 4 bits/feature of "worse" (450) is dominated by (3, 490): every point dominated
    assert d["better>worse"].statement() == (
        "Level C: better Pareto-dominates worse on (bits, len): yes, 4 of 4 points dominated")
    # crossing curves: a is better at low bits, b at high bits -> neither dominates
    a = [(1, 200), (3, 300)]
    b = [(1, 100), (3, 450)]
    assert pareto.count_dominated(a, b, mm) == 1 and not pareto.scheme_dominates(a, b, mm)
    assert pareto.count_dominated(b, a, mm) == 1 and not pareto.scheme_dominates(b, a, mm)
    assert not pareto.scheme_dominates(a, [], mm) and not pareto.scheme_dominates([], a, mm)


def test_by_level_uses_each_levels_metric_and_sense():
    rows = {
        "x": [{"avg_bits_per_feature": 1.0, "psnr_db": 30.0, "state_mse": 0.01, "mean_episode_length": 100.0}],
        "y": [{"avg_bits_per_feature": 2.0, "psnr_db": 25.0, "state_mse": 0.02, "mean_episode_length": 200.0},
              {"avg_bits_per_feature": 3.0, "psnr_db": None, "state_mse": 0.03, "mean_episode_length": 300.0}],
    }
    res = {lvl: {(d.x, d.y): d for d in ds} for lvl, ds in pareto.by_level(rows).items()}
    assert res["A"][("x", "y")].holds and res["A"][("x", "y")].total == 1  # the None PSNR is left out
    assert res["B"][("x", "y")].holds and res["B"][("x", "y")].total == 2  # lower MSE is better
    assert not res["C"][("x", "y")].holds and not res["C"][("y", "x")].holds  # a trade-off
    claims = pareto.check_claims(pareto.by_level({"dynamic-A": rows["x"], "static (robot_paper)": rows["y"]}),
                                 {"dynamic-A": "dynamic-A", "static (robot_paper)": "static"})
    assert {(c["level"], c["x"], c["y"], c["ours"], c["agrees"]) for c in claims} == {
        ("A", "dynamic-A", "static (robot_paper)", True, True), ("B", "dynamic-A", "static (robot_paper)", True, True)}


def test_reference_points_are_theirs():
    assert all(s.source == reference.SOURCE == "Talli et al. (their code)" for s in reference.REFERENCE)
    static_c = next(s for s in reference.series_for("mean_episode_length") if s.scheme == "static")
    assert static_c.points[-1] == (6, 492.2) and static_c.robot == "paper"
    assert {s.scheme for s in reference.series_for("psnr_db")} == {"static", "dynamic-A"}


# --------------------------------------------------------------------------- policy maps


def test_policy_maps_on_tiny_random_models(tmp_path: Path):
    m = tiny_models(tmp_path / "models")
    cfg = policy_maps.PolicyMapConfig(vqvae=str(m["vqvae"]), robot=str(m["robot"]), observer_a=str(m["observer_A"]),
                                      observer_c=str(m["observer_C"]), grid=3, warmup=2)
    maps = policy_maps.compute(cfg)
    assert set(maps["projections"]) == {"theta_xdot", "theta_thetadot"}
    for p in maps["projections"].values():
        assert len(p["theta"]) == len(p["y"]) == 3
        pr, h = np.asarray(p["p_right"]), np.asarray(p["entropy_bits"])
        assert pr.shape == h.shape == (3, 3)
        assert ((pr >= 0) & (pr <= 1)).all() and ((h >= 0) & (h <= 1 + 1e-9)).all()
        np.testing.assert_allclose(h, policy_maps.binary_entropy(pr))
        for lvl in ("A", "C"):
            b = np.asarray(p[f"bits_per_step_{lvl}"])
            assert b.shape == (3, 3) and ((b >= 0) & (b <= 48)).all()
    files = policy_maps.write(maps, tmp_path / "out", "tiny maps: 3x3 cells")
    assert Path(files["png"]).read_bytes()[:4] == b"\x89PNG"
    assert len(Path(files["csv"]).read_text().splitlines()) == 1 + 2 * 9


def test_warmup_trajectory_ends_at_the_state_and_steps_back_one_tau():
    s = np.array([[0.0, 1.0, 0.1, -2.0]])
    traj = policy_maps.warmup_trajectories(s, 3)
    assert traj.shape == (4, 1, 4)
    np.testing.assert_allclose(traj[-1], s)
    np.testing.assert_allclose(traj[-2, 0], [-0.02, 1.0, 0.14, -2.0])


def test_report_finds_the_maps_models_in_the_results(tmp_path: Path):
    m = tiny_models(tmp_path / "models")
    results = synthetic_results(tmp_path / "eval.json", models=m)
    summary = make_report(results, tmp_path / "results", tmp_path / "README.md", quick=True, echo=None)
    assert summary["policy_maps"]["grid"] == 7
    assert summary["policy_maps"]["observers"] == {"A": str(m["observer_A"]), "C": str(m["observer_C"])}
    assert (tmp_path / "results" / "policy_maps.png").is_file()
    report = (tmp_path / "results" / "REPORT.md").read_text()
    assert "(policy_maps.png)" in report
    # the AoI figure: Level C closest to 0.15 (0.1 resolves to the same checkpoint: once) and Level A
    ae = json.loads((tmp_path / "results" / "aoi_entropy.json").read_text())
    assert set(ae["observers"]) == {"C beta=0.15", "A beta=1"}
    assert ae["config"]["episodes"] == 3
    assert "(aoi_entropy.png)" in report


@pytest.mark.parametrize("static_bits", [0, 6])
def test_aoi_entropy_probe_counts_every_step_at_its_age(tmp_path: Path, static_bits: int):
    """Static observers make the AoI known: 6 bits every step = AoI 0 always; nothing ever sent =
    AoI k at step k. Every step but an episode's first is counted, at the level sent."""
    from dfc_ros.eval.evaluate import EvalConfig, evaluate

    m = tiny_models(tmp_path / "models")
    probe = aoi_entropy.AoiEntropyProbe(max_aoi=4, entropy_bins=5)
    n = 6
    ev = evaluate(EvalConfig(episodes=n, seed=3, static_bits=static_bits, robot=str(m["robot"]), vqvae=str(m["vqvae"]),
                             estimator="", psnr=False, threads=1), probe)
    counts = probe.counts
    assert counts.shape == (5, 5, 7)
    assert counts[..., [lv for lv in range(7) if lv != static_bits]].sum() == 0
    total = round(ev["mean_episode_length"] * n)
    if static_bits == 6:
        assert counts[0].sum() == total - n and counts[1:].sum() == 0
    else:
        assert counts[0].sum() == 0 and 0 < counts.sum() <= total - n
        assert counts[1].sum() == n  # every episode lives past step 1 (CartPole cannot fall in 2 steps)
    cond = aoi_entropy.conditional(counts)
    filled = counts.sum(-1) > 0
    np.testing.assert_allclose(cond[filled].sum(-1), 1.0)
    assert np.isnan(cond[~filled]).all()
