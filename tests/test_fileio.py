"""Output folders are one unit: an interrupted run leaves the previous complete run, or nothing."""
import pytest

from phev_ocp.errors import InputError
from phev_ocp.fileio import atomic_write_text, check_output_dir, staged_dir


def test_a_finished_stage_replaces_the_folder_whole(tmp_path):
    out = tmp_path / "run"
    with staged_dir(out) as d:
        atomic_write_text(d / "a.txt", "1")
        atomic_write_text(d / "b.txt", "1")
    with staged_dir(out) as d:
        atomic_write_text(d / "a.txt", "2")
    assert sorted(p.name for p in out.iterdir()) == ["a.txt"]
    assert (out / "a.txt").read_text() == "2"
    assert [p.name for p in tmp_path.iterdir()] == ["run"]


@pytest.mark.parametrize("exc", [KeyboardInterrupt, RuntimeError])
def test_an_interrupted_stage_leaves_the_previous_run(tmp_path, exc):
    out = tmp_path / "run"
    with staged_dir(out) as d:
        atomic_write_text(d / "result.json", "old")
    with pytest.raises(exc):
        with staged_dir(out) as d:
            atomic_write_text(d / "result.json", "new")
            raise exc()
    assert (out / "result.json").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["run"]


def test_an_interrupted_first_run_leaves_nothing(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with staged_dir(tmp_path / "run") as d:
            atomic_write_text(d / "result.json", "new")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_while_plotting_keeps_the_previous_run(tmp_path, monkeypatch):
    import phev_ocp
    import phev_ocp.plots

    r = phev_ocp.solve("manhattan_bwd", solver="dp_fast", horizon_steps=20, quiet=True)
    out = tmp_path / "run"
    r.write(out, plots=False)
    before = sorted(p.name for p in out.iterdir())

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(phev_ocp.plots, "plot_result", interrupted)
    with pytest.raises(KeyboardInterrupt):
        r.write(out, plots=True)
    assert sorted(p.name for p in out.iterdir()) == before
    assert [p.name for p in tmp_path.iterdir()] == ["run"]


@pytest.mark.parametrize("bad", ["file", "under_file", "/dev/null", "/proc/x"])
def test_unusable_output_paths_are_refused(tmp_path, bad):
    f = tmp_path / "f"
    f.write_text("x")
    path = {"file": f, "under_file": f / "sub"}.get(bad, bad)
    with pytest.raises(InputError, match="--out"):
        check_output_dir(path)
