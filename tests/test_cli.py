"""The command line: help, version, JSON contracts, export, and errors without tracebacks."""

import json
import subprocess
import sys

import pytest

from dsebench.bench.cli import build_parser, main

SUBCOMMANDS = [[], ["grid"], ["grid", "info"], ["grid", "powerflow"], ["grid", "export"], ["list"], ["simulate"],
               ["dataset"], ["dataset", "build"], ["dataset", "info"]]


def run(*args):
    return subprocess.run([sys.executable, "-m", "dsebench.bench.cli", *args], capture_output=True, text=True)


@pytest.mark.parametrize("cmd", SUBCOMMANDS, ids=lambda c: " ".join(c) or "top")
def test_help_everywhere(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main([*cmd, "--help"])
    assert e.value.code == 0
    assert "usage: dsebench" in capsys.readouterr().out


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.startswith("dsebench ")


def test_powerflow_json_contract(capsys):
    assert main(["grid", "powerflow", "--case", "ieee39", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert [b["bus"] for b in data["buses"]] == list(range(1, 40))
    assert set(data["buses"][0]) >= {"bus", "vm", "va_deg"}
    g01 = data["generators"][0]
    assert g01["name"] == "G01" and g01["bus"] == 39 and g01["p_mw"] == pytest.approx(1000.0)
    assert set(g01) >= {"name", "bus", "p_mw", "q_mvar"}


def test_info_json_contract(capsys):
    assert main(["grid", "info", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    b1 = data["buses"][0]
    assert b1["bus"] == 1 and b1["name"] == "Bus 01" and b1["base_kv"] == 345.0 and b1["hv"] is True
    assert data["buses"][30]["hv"] is False  # bus 31, generator terminal
    assert b1["scc_mva"] > 0
    assert {"name": "G05", "bus": 34, "mva": 300.0}.items() <= data["generators"][4].items()
    assert len(data["branches"]) == 46 and data["branches"][0]["name"] == "1-2"
    assert data["scc_ranking"][0] == 39 and sorted(data["scc_ranking"]) == list(range(1, 40))
    assert list(data["layouts"]) == [f"A{i}" for i in range(1, 9)] + [f"B{i}" for i in range(1, 10)]


def test_human_readable_outputs(capsys):
    assert main(["grid", "powerflow"]) == 0
    out = capsys.readouterr().out
    assert "converged" in out and "Bus 39" in out and "G10" in out
    assert main(["list", "layouts"]) == 0
    assert "B9" in capsys.readouterr().out


def test_export_then_run_elsewhere(tmp_path, capsys):
    assert main(["grid", "export", "--case", "ieee39", "--format", "psse", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "ieee39.raw").exists() and (tmp_path / "ieee39.dyr").exists()
    assert not list(tmp_path.glob(".*tmp"))  # nothing half-written left behind
    capsys.readouterr()
    assert main(["grid", "powerflow", "--case", str(tmp_path / "ieee39.raw"), "--json"]) == 0
    theirs = json.loads(capsys.readouterr().out)
    assert main(["grid", "powerflow", "--json"]) == 0
    ours = json.loads(capsys.readouterr().out)
    assert theirs["buses"] == ours["buses"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["grid", "info", "--case", "nowhere"], "case 'nowhere' not found"),
        (["grid", "powerflow", "--case", "BADFILE"], "BASKV"),
        (["list", "layouts", "--dyr", "missing.dyr"], "missing.dyr not found"),
    ],
)
def test_user_errors_one_line_no_traceback(args, message, tmp_path):
    if "BADFILE" in args:
        from dsebench.grid_models.io import builtin_case_dir

        lines = (builtin_case_dir("ieee39") / "ieee39.raw").read_text().splitlines()
        lines[3] = lines[3].replace("345.0000", "x", 1)
        bad = tmp_path / "bad.raw"
        bad.write_text("\n".join(lines))
        args = [str(bad) if a == "BADFILE" else a for a in args]
    res = run(*args)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dsebench: error:") and message in lines[0]


def test_bad_option_is_usage_error():
    res = run("grid", "powerflow", "--tol", "abc")
    assert res.returncode == 2 and "Traceback" not in res.stderr and "invalid float value" in res.stderr


def test_parser_builds():
    assert build_parser().prog == "dsebench"


def test_simulate_csv(tmp_path, capsys):
    import pandas as pd

    out = tmp_path / "traj.csv"
    assert main(["simulate", "--case", "ieee39", "--outage", "2-3", "--fault-line", "16-17", "--fault-location",
                 "0.5", "--t-fault", "1.0", "--clear", "0.10", "--trip", "--duration", "2", "--rate", "50",
                 "--out", str(out)]) == 0
    df = pd.read_csv(out)
    assert len(df) == 101 and df.columns[0] == "t" and len(df.columns) == 178
    assert list(df.columns[1:4]) == ["V_01", "theta_01", "f_01"]
    assert list(df.columns[-6:]) == ["omega_G10", "delta_G10", "psi1d_G10", "psi1q_G10", "psi2q_G10", "psifd_G10"]
    row = df.index[df["t"].round(6) == 1.0][0]
    assert df.loc[row, "V_16"] == pytest.approx(df.loc[0, "V_16"], abs=1e-7)  # last pre-fault sample
    assert abs(df.loc[row + 1, "V_16"] - df.loc[0, "V_16"]) > 0.05


def test_simulate_reports_loss_of_synchronism(tmp_path):
    res = run("simulate", "--fault-bus", "34", "--clear", "0.3", "--duration", "3", "--json",
              "--out", str(tmp_path / "x.csv"))
    assert res.returncode == 0 and "loss of synchronism" in res.stderr
    assert json.loads(res.stdout)["stable"] is False


@pytest.mark.parametrize("args, message", [
    (["--fault-bus", "99"], "--fault-bus 99: no such bus"),
    (["--fault-line", "1-99"], "--fault-line 1-99: no such branch"),
    (["--fault-bus", "16", "--trip"], "needs a line fault"),
    (["--outage", "nope"], "unknown branch 'nope'"),
    (["--fault-bus", "16", "--fault-impedance", "a,b"], "give R,X"),
])
def test_simulate_bad_input(tmp_path, args, message):
    out = tmp_path / "x.csv"
    res = run("simulate", *args, "--duration", "2", "--out", str(out))
    assert res.returncode == 2 and message in res.stderr and "Traceback" not in res.stderr
    assert not out.exists()


def test_dataset_build_and_info(tmp_path, capsys):
    d = tmp_path / "ds"
    assert main(["dataset", "build", "--preset", "small", "--scenarios", "6", "--out", str(d), "-j", "1",
                 "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["shape"][0] == 6 and info["shape"][2] == 177
    assert main(["dataset", "info", str(d)]) == 0
    assert "6 scenarios" in capsys.readouterr().out
    res = run("dataset", "info", str(tmp_path))
    assert res.returncode == 2 and "no manifest.json" in res.stderr
    res = run("dataset", "build", "--preset", "huge")
    assert res.returncode == 2 and "unknown dataset preset 'huge'" in res.stderr


def test_list_estimators(capsys):
    assert main(["list", "estimators", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert {"shred", "sdn", "ensemble"} <= set(rows)
    assert rows["shred"]["status"] == "ok" and rows["shred"]["origin"] == "built-in"


def test_observability_command(capsys):
    assert main(["observability", "--layout", "A8", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["layout"] == [39] and res["verdict"] in ("unobservable", "weakly observable")
    assert main(["observability", "--layout", "A1"]) == 0
    assert "verdict: observable" in capsys.readouterr().out
    bad = run("observability", "--layout", "Z9")
    assert bad.returncode == 2 and "neither a layout name" in bad.stderr


def test_powerflow_needs_no_dynamics_but_simulate_names_the_unsupported_model(tmp_path, capsys):
    assert main(["grid", "export", "--case", "ieee39", "--format", "psse", "--out", str(tmp_path)]) == 0
    dyr = tmp_path / "ieee39.dyr"
    dyr.write_text("    39 'GENSAL'  1  5.0 0.0 /\n" + dyr.read_text())  # a model dsebench does not read yet
    capsys.readouterr()
    assert main(["grid", "powerflow", "--case", str(tmp_path / "ieee39.raw"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["buses"]
    assert main(["grid", "powerflow", "--case", str(tmp_path / "ieee39.raw"), "--dyr", str(dyr)]) == 2
    err = capsys.readouterr().err
    assert "ieee39.dyr:1" in err and "GENSAL" in err and "Traceback" not in err
