"""The Python API: the doctests of docs/python.md and phev_ocp.api, and its contract with the CLI."""
import doctest
from pathlib import Path

import pytest

import phev_ocp
from phev_ocp.cli import main

DOCS = Path(__file__).resolve().parent.parent / "docs"


def test_docs_python_md_examples_run():
    res = doctest.testfile(str(DOCS / "python.md"), module_relative=False,
                           optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert res.attempted > 10 and res.failed == 0


def test_api_module_doctest():
    import phev_ocp.api

    res = doctest.testmod(phev_ocp.api, optionflags=doctest.ELLIPSIS)
    assert res.attempted > 0 and res.failed == 0


def test_bad_input_raises_the_line_the_cli_prints(capsys, tmp_path):
    with pytest.raises(phev_ocp.InputError) as e:
        phev_ocp.solve("hdudds_bwd", sets={"solver": "no_such_preset"})
    rc = main(["solve", "hdudds_bwd", "--out", str(tmp_path / "never"), "--set", "solver=no_such_preset"])
    assert rc == 2
    assert capsys.readouterr().err.strip() == f"phev-ocp: error: {e.value}"
    assert not (tmp_path / "never").exists()
    with pytest.raises(phev_ocp.InputError) as k:
        phev_ocp.solve("hdudds_bwd", solver="no_such_preset")
    assert str(k.value) == str(e.value).replace("--set solver", "keyword solver")


def test_an_unknown_override_is_refused_by_name():
    with pytest.raises(phev_ocp.InputError, match="no_such_key"):
        phev_ocp.solve("hdudds_bwd", no_such_key=1)


def test_a_mapping_problem_and_solver_options():
    r = phev_ocp.solve({"cycle": "manhattan", "model": "bwd", "soc_initial": 0.3, "soc_final": 0.3,
                        "solver": "dp_fast", "horizon_steps": 60}, solver_options={"soc_levels": 61}, quiet=True)
    assert r.status == "ok" and r.summary["n_steps"] == 60
    assert r.metadata["options"]["soc_levels"] == 61


def test_result_plot_returns_figures_without_a_folder():
    r = phev_ocp.solve("manhattan_bwd", solver="dp_fast", horizon_steps=40, quiet=True)
    figs = r.plot()
    assert len(figs) == 4 and all(hasattr(f, "savefig") for f in figs)


def test_the_api_names_are_not_shadowed_by_submodules():
    """Importing every submodule must leave phev_ocp.solve / .simulate ... the API functions (a
    submodule of the same name would replace them on the package)."""
    import importlib
    import pkgutil
    import types

    for mod in pkgutil.walk_packages(phev_ocp.__path__, "phev_ocp."):
        importlib.import_module(mod.name)
    for name in phev_ocp.__all__:
        assert not isinstance(getattr(phev_ocp, name), types.ModuleType), name
    assert phev_ocp.simulate.__module__ == "phev_ocp.api"
