"""``phev-ocp reproduce`` and ``phev-ocp bench`` end to end on a tiny configuration: each study's
``PROBLEM_SETS`` hook shortens its runs, ``--out`` points into a temporary folder, and nothing
is written into docs/ (the studies' default folder)."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from phev_ocp.cli import main
from phev_ocp.errors import project_root

DOCS = project_root() / "docs"


STUDY_FILES = ("table2.csv", "table2.md", "nlp_vs_dp.csv", "nlp_vs_dp.md", "bench_dp.json", "bench_nlp.json")


def _docs_state():
    """What the studies would write into docs/ by default (other files there are edited by people)."""
    return {p: p.stat().st_mtime_ns for p in DOCS.rglob("*") if p.is_file() and p.name in STUDY_FILES}


@pytest.fixture
def docs_untouched():
    before = _docs_state()
    yield
    assert _docs_state() == before, "a study wrote into docs/"


#: an identification the studies get instead of running FWD experiments: constants far enough
#: from the estimated ones that a row which ignored them would show it
FAKE_IDENTIFIED = {"rc_engine_on_fraction": 0.9, "rc_engine_on_shift_m_fraction": 0.95,
                   "rc_engine_on_shift_no_m_fraction": 0.9, "rc_shift_m_fraction": 0.95,
                   "rc_shift_no_m_fraction": 0.9, "time_to_idle_s": 0.6}


@pytest.fixture
def fake_identification(monkeypatch):
    from phev_ocp.commands import identify
    from phev_ocp.params import load_params

    tr = load_params().transient
    found = {"values": dict(FAKE_IDENTIFIED), "defaults": {k: float(getattr(tr, k)) for k in FAKE_IDENTIFIED},
             "n_experiments": 7, "quick": True}
    calls = []
    monkeypatch.setattr(identify, "load_or_identify", lambda folder, params, quick=False: calls.append(quick) or found)
    return calls


def _identified_sets():
    return {f"param_overrides.transient.{k}": v for k, v in FAKE_IDENTIFIED.items()}


def test_reproduce_table2_tiny(tmp_path, monkeypatch, docs_untouched, fake_identification):
    from phev_ocp.studies import table2

    monkeypatch.setattr(table2, "CYCLES", ("manhattan",))
    monkeypatch.setattr(table2, "PROBLEM_SETS", {"horizon_steps": 30})
    out = tmp_path / "t2"
    assert main(["--quiet", "reproduce", "table2", "--fast", "--out", str(out)]) == 0
    assert fake_identification == [True]  # --fast: the quick identification
    assert sorted(p.name for p in out.iterdir()) == ["table2.csv", "table2.md"]
    rows = list(csv.DictReader((out / "table2.csv").open()))
    assert [(r["cycle"], r["model"], r["status"]) for r in rows] == [("manhattan", "bwd", "ok"),
                                                                      ("manhattan", "ext-bwd", "ok"),
                                                                      ("manhattan", "ext-bwd-id", "ok")]
    # the table's numbers are the solves' own: the same problems solved directly, the identified
    # row with the identified constants
    from phev_ocp.problem import load_problem, problems_dir, solve

    for r, extra in ((rows[1], {}), (rows[2], _identified_sets())):
        res = solve(load_problem(problems_dir() / "manhattan_ext_bwd.yaml",
                                 {"solver": "dp_fast", "horizon_steps": 30, **extra}))
        assert float(r["fuel_l"]) == pytest.approx(res.summary["fuel_l"], abs=5e-5)
        assert (int(r["n_engine_on"]), int(r["n_gear_shifts"])) == (res.summary["n_engine_on"], res.summary["n_gear_shifts"])
        assert float(r["fuel_l"]) > float(rows[0]["fuel_l"]) * (1 - 1e-6)  # EXT-BWD never below BWD
    assert rows[2]["fuel_l"] != rows[1]["fuel_l"]
    md = (out / "table2.md").read_text()
    assert "| manhattan | EXT-BWD (identified) | ok" in md
    assert "| transient.rc_shift_m_fraction | 0.840 | 0.950 |" in md


def test_reproduce_table3_tiny(tmp_path, monkeypatch, docs_untouched, fake_identification):
    """Table 3 on one cycle cut to 60 steps: every row is a real closed loop on the plant (status
    ok, no bound left), the DP column is the solve's own, and the excess is computed from it."""
    from phev_ocp.problem import load_problem, problems_dir, solve
    from phev_ocp.studies import table3

    monkeypatch.setattr(table3, "CYCLES", ("manhattan",))
    monkeypatch.setattr(table3, "PROBLEM_SETS", {"horizon_steps": 60})
    out = tmp_path / "t3"
    assert main(["--quiet", "reproduce", "table3", "--fast", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["table3.csv", "table3.json", "table3.md", "table3_soc.png"]
    rep = json.loads((out / "table3.json").read_text())
    assert list(rep["cycles"]) == ["manhattan"]
    c = rep["cycles"]["manhattan"]
    assert c["n_steps"] == 60
    rows = c["strategies"] + c["ecms_dp_lambda"] + c["bwd_plant"]
    assert {r["strategy"] for r in c["strategies"]} >= {s for s, _ in table3.STRATEGIES}
    assert all(r["status"] == "ok" and r["n_violating_steps"] == 0 for r in rows), \
        [(r["strategy"], r["status"]) for r in rows]
    res = solve(load_problem(problems_dir() / "manhattan_ext_bwd.yaml", {"solver": "dp_fast", "horizon_steps": 60}))
    assert c["dp_at_target"]["fuel_l"] == pytest.approx(res.summary["fuel_l"], rel=1e-9)
    for r in c["strategies"]:
        assert r["excess_pct"] == pytest.approx(100.0 * (r["fuel_l"] / r["dp_fuel_at_soc_l"] - 1.0))
    csv_rows = list(csv.DictReader((out / "table3.csv").open()))
    assert [r["strategy"] for r in csv_rows if r["cycle"] == "manhattan"][:3] == [s for s, _ in table3.STRATEGIES]
    # the identified section: the same rows on EXT-BWD with the identified constants, its own DP
    ident = rep["identified"]["cycles"]["manhattan"]
    assert rep["identified"]["values"] == FAKE_IDENTIFIED
    assert [r["strategy"] for r in ident["strategies"]] == [v[0] for v in table3._variants("manhattan", presets=False)]
    assert all(r["status"] == "ok" and r["n_violating_steps"] == 0 for r in ident["strategies"])
    assert not ident["bwd_plant"] and not ident["ecms_dp_lambda"]
    res_id = solve(load_problem(problems_dir() / "manhattan_ext_bwd.yaml",
                                {"solver": "dp_fast", "horizon_steps": 60, **_identified_sets()}))
    assert ident["dp_at_target"]["fuel_l"] == pytest.approx(res_id.summary["fuel_l"], rel=1e-9)
    assert ident["dp_at_target"]["fuel_l"] != pytest.approx(c["dp_at_target"]["fuel_l"], rel=1e-6)
    for r in ident["strategies"]:
        assert r["excess_pct"] == pytest.approx(100.0 * (r["fuel_l"] / r["dp_fuel_at_soc_l"] - 1.0))
    assert {r["ext_bwd_constants"] for r in csv_rows} == {"estimated", "identified"}
    assert "## On the identified EXT-BWD" in (out / "table3.md").read_text()


def test_bench_ecms_tiny(tmp_path, monkeypatch, docs_untouched, capsys):
    """bench ecms on the first 80 s of hdudds: every strategy's run is ok and timed, and the whole
    simulate includes the eq. 41 regression runs."""
    from phev_ocp.studies import bench_ecms

    rows = (project_root() / "cycles" / "hdudds.csv").read_text().splitlines()
    first = next(i for i, r in enumerate(rows) if r[:1].isdigit())
    short = tmp_path / "short.csv"
    short.write_text("\n".join(rows[:first + 81]) + "\n")
    monkeypatch.setattr(bench_ecms, "CYCLE", str(short))
    out = tmp_path / "bench"
    assert main(["--quiet", "bench", "ecms", "--out", str(out)]) == 0
    rep = json.loads((out / "ecms.json").read_text())
    assert set(rep["strategies"]) == {k for k, _, _ in bench_ecms.STRATEGIES}
    for r in rep["strategies"].values():
        assert r["status"] == "ok" and r["hdudds_steps"] == 80
        assert 0 < r["step_ms_median"] <= r["step_ms_worst"]
    for w in rep["simulate_with_eq41"].values():
        assert w["status"] == "ok" and w["runs"] >= 3


def test_bench_dp_tiny(tmp_path, monkeypatch, docs_untouched, capsys):
    from phev_ocp.studies import bench_dp

    monkeypatch.setattr(bench_dp, "PROBLEM_SETS", {"horizon_steps": 20})
    out = tmp_path / "bench"
    assert main(["--quiet", "bench", "dp", "--fast", "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    stored = json.loads((out / "bench_dp.json").read_text())
    assert printed == stored and stored["preset"] == "dp_fast"
    for model in ("bwd", "ext-bwd"):
        run = stored["runs"][model]
        assert run["status"] == "ok" and run["n_steps"] == 20
        assert 0 < run["tabulation_s"] < run["wall_s"] and run["recursion_s"] > 0
        assert run["tabulation_backend"] in ("c-openmp", "c", "casadi-vm")


@pytest.fixture
def tiny_nlp_study(monkeypatch):
    from phev_ocp.studies import nlp_vs_dp

    monkeypatch.setattr(nlp_vs_dp, "CYCLES", ("manhattan",))
    monkeypatch.setattr(nlp_vs_dp, "MODELS", (("bwd", "bwd"),))
    monkeypatch.setattr(nlp_vs_dp, "PROBLEM_SETS", {"horizon_steps": 25})
    monkeypatch.setitem(nlp_vs_dp.SETTINGS, True, {**nlp_vs_dp.SETTINGS[True], "short_horizons": (6,),
                                                    "bonmin_time_s": 10.0, "ipopt_wall_s": 20.0,
                                                    "rounding_attempts": 1})


def test_reproduce_nlp_tiny(tmp_path, tiny_nlp_study, docs_untouched):
    """One full-cycle row (25 steps) and one short horizon (6 steps).  Bonmin raises on the
    6-step problem ("Uncaught error in Bonmin"): that is a failed row, not a traceback."""
    out = tmp_path / "nlp"
    assert main(["--quiet", "reproduce", "nlp", "--fast", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["nlp_vs_dp.csv", "nlp_vs_dp.md"]
    rows = list(csv.DictReader((out / "nlp_vs_dp.csv").open()))
    assert [(r["section"], r["cycle"], r["model"], int(r["n_steps"])) for r in rows] == \
        [("full", "manhattan", "bwd", 25), ("short", "manhattan", "bwd", 6)]
    for r in rows:
        assert (r["dp_status"], r["relaxed_status"], r["rounded_status"]) == ("ok", "ok", "ok")
        # every method was asked for the DP's own final SoC
        assert float(r["rounded_soc_final"]) == pytest.approx(float(r["dp_soc_final"]), abs=1e-6)
    assert rows[1]["bonmin_status"] in ("ok", "failed")
    if rows[1]["bonmin_status"] == "failed":
        assert rows[1]["bonmin_detail"].startswith("minlp:")


def test_bench_nlp_tiny(tmp_path, tiny_nlp_study, docs_untouched, capsys, monkeypatch):
    from phev_ocp.studies import nlp_vs_dp

    # hdudds stands still for ~20 steps; with 25 steps the fixed-integer NLP finds no way back to
    # SoC_f = 0.30 (Infeasible_Problem_Detected), with 40 it does
    monkeypatch.setattr(nlp_vs_dp, "PROBLEM_SETS", {"horizon_steps": 40})
    out = tmp_path / "bench"
    assert main(["--quiet", "bench", "nlp", "--fast", "--out", str(out)]) == 0
    stored = json.loads((out / "bench_nlp.json").read_text())
    assert json.loads(capsys.readouterr().out) == stored
    assert stored["n_steps"] == 40 and stored["status"] == "ok", stored["message"]
    assert stored["relaxed_return_status"] == "Solve_Succeeded" and stored["rounded_fuel_l"] >= 0
