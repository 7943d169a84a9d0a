"""The coopmpc command."""

from __future__ import annotations

import pytest
import yaml

from coopmpc.cli import main
from coopmpc.result import load_result
from coopmpc.scenario import builtin_scenarios


def test_list_names_every_builtin(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in builtin_scenarios())


def test_check_accepts_a_builtin_and_rejects_a_bad_file(tmp_path, capsys):
    assert main(["check", "paper-2"]) == 0
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"name": "x"}))
    assert main(["check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "agents" in err and "Field required" in err


def test_run_writes_result_metrics_and_plots_and_fails_when_not_converged(tmp_path, capsys):
    code = main(["run", "paper-1", "--duration", "0.2", "--out", str(tmp_path), "--quiet"])
    assert code == 1  # 0.2 s does not reach the goal
    out = capsys.readouterr().out
    assert "converged (1 cm, 0.01 rad)" in out and "NOT OK" in out
    assert load_result(tmp_path).complete
    assert (tmp_path / "metrics.json").exists() and (tmp_path / "paths_top.png").exists()


def test_plot_command(tmp_path, capsys):
    main(["run", "paper-1", "--duration", "0.1", "--out", str(tmp_path), "--quiet", "--no-plots"])
    (tmp_path / "metrics.json").unlink()
    assert main(["plot", str(tmp_path)]) == 0
    assert (tmp_path / "object_errors.png").exists() and (tmp_path / "metrics.json").exists()
    assert "verdict" in capsys.readouterr().out


@pytest.mark.parametrize("damage", ["empty", "truncated", "garbage"])
def test_plot_rejects_a_damaged_result_in_one_line(tmp_path, capsys, damage):
    main(["run", "paper-1", "--duration", "0.1", "--out", str(tmp_path), "--quiet", "--no-plots"])
    path = tmp_path / "result.npz"
    data = path.read_bytes()
    path.write_bytes(
        {"empty": b"", "truncated": data[: len(data) // 2], "garbage": b"PK\x03\x04" + bytes(500)}[damage]
    )
    capsys.readouterr()
    assert main(["plot", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "result.npz is damaged" in err


def test_an_unwritable_output_folder_is_refused_before_the_run(tmp_path, capsys):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    assert main(["run", "paper-1", "--out", str(blocked / "run"), "--quiet"]) == 2
    assert "cannot be written" in capsys.readouterr().err


def test_run_takes_solver_options_and_rejects_a_malformed_one(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["run", "paper-2", "--solver", "rti", "--duration", "0.2", "--out", str(out), "--quiet"]
    main([*args, "--no-plots", "--option", "compile=false", "--option", "max_corrections=0"])
    meta = load_result(out).meta
    assert meta["solver"] == "rti"
    assert meta["solver_options"]["compile"] is False and meta["solver_options"]["max_corrections"] == 0
    assert main([*args, "--option", "compile"]) == 2
    assert "expected KEY=VALUE" in capsys.readouterr().err


def test_show_prints_a_builtin_that_loads_as_a_file(tmp_path, capsys):
    assert main(["show", "paper-2"]) == 0
    path = tmp_path / "mine.yaml"
    path.write_text(capsys.readouterr().out)
    assert main(["check", str(path)]) == 0


def test_list_marks_the_scenarios_that_need_the_robot_models(monkeypatch, capsys):
    from coopmpc import robots

    monkeypatch.setattr(robots, "robot_model_dirs", lambda: [])
    assert main(["list"]) == 0
    lines = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()}
    assert "coopmpc[robots]" in lines["tiago-3-table"] and "coopmpc[robots]" in lines["aerial-2-bar"]
    assert "coopmpc[robots]" not in lines["paper-1"]


def test_run_rejects_a_misspelt_option_before_running(tmp_path, capsys):
    args = ["run", "paper-2", "--solver", "rti", "--duration", "0.2", "--out", str(tmp_path), "--quiet"]
    assert main([*args, "--option", "max_correction=1"]) == 2
    assert "did you mean 'max_corrections'" in capsys.readouterr().err
    assert not (tmp_path / "result.npz").exists()


def test_the_files_solver_options_stay_with_its_solver(tmp_path):
    """tiago-3-table's file sets IPOPT options; a run with --solver rti must not be handed them."""
    from coopmpc import load_scenario

    data = load_scenario("paper-2").with_changes({"controller.solver_options": {"ipopt.tol": 1e-6}})
    path = tmp_path / "p2.yaml"
    path.write_text(yaml.safe_dump(data.model_dump(mode="json")))
    args = ["run", str(path), "--solver", "rti", "--duration", "0.1", "--out", str(tmp_path / "r"), "--quiet"]
    assert main([*args, "--no-plots"]) == 1  # ran (0.1 s does not converge), not rejected (2)
    assert "ipopt.tol" not in load_result(tmp_path / "r").meta["solver_options"]


def test_run_sets_scenario_fields_and_rejects_one_that_does_not_exist(tmp_path, capsys):
    """``--set`` changes the scenario as a file would (here the stop check and the horizon's
    substeps, recorded in the result's scenario); a misspelt field is refused before the run."""
    out = tmp_path / "run"
    args = ["run", "paper-1", "--solver", "rti", "--duration", "0.2", "--out", str(out), "--quiet"]
    args.append("--no-plots")
    sets = ["--set", "controller.check_stop=true", "--set", "controller.rk_substeps=3"]
    assert main([*args, *sets, "--option", "compile=false"]) in (0, 1)
    controller = load_result(out).meta["scenario"]["controller"]
    assert controller["check_stop"] is True and controller["rk_substeps"] == 3
    assert main([*args, "--set", "controller.check_stops=true"]) == 2
    assert "check_stops" in capsys.readouterr().err
