"""``doeflow doe``: CSV output, model-aware columns and flag errors."""

from __future__ import annotations

import io

import numpy as np
import pandas as pd
import pytest

from doeflow.pipelines.cli import main
from tests.conftest import ROOT
from tests.test_cli_simulate import run_cli

FLAGSHIP = str(ROOT / "studies" / "quarter_car_inerter.toml")

FACTORS = ["--factor", "k=18000:30000", "--factor", "c=600:1800", "--factor", "b=5:35", "--factor", "kt=50000:90000"]


def test_l27_for_the_interaction_form(tmp_path, capsys):
    out = tmp_path / "design.csv"
    code = main(["doe", "L27", *FACTORS, "--model", "interaction", "--interaction-features", "k,c,b", "--out", str(out)])
    assert code == 0
    table = pd.read_csv(out)
    assert list(table.columns) == ["k", "c", "b", "kt"] and len(table) == 27
    assert "columns 1, 2, 5, 9" in capsys.readouterr().err
    assert sorted(table["b"].unique()) == [5.0, 20.0, 35.0]


def test_the_aliases_of_a_fraction_are_listed_and_a_full_factorial_has_none(capsys):
    # Three two-level factors in L4 are the half fraction I = +-ABC: each main effect carries
    # the other two's interaction, +-1; in L8 they are the full 2^3, which aliases nothing.
    three = ["--factor", "x=0:1", "--factor", "y=0:1", "--factor", "z=0:1", "--model", "linear"]
    assert main(["doe", "L4", *three]) == 0
    aliases = [line for line in capsys.readouterr().err.splitlines() if line.startswith("# alias:")]
    assert sorted(line.split(" -> ")[0] for line in aliases) == ["# alias: x*y", "# alias: x*z", "# alias: y*z"]
    assert all(line.split(" -> ")[1] in {f"{main} {sign}1" for main in "xyz" for sign in "+-"} for line in aliases)
    assert main(["doe", "L8", *three]) == 0
    assert "# alias:" not in capsys.readouterr().err


def test_an_out_file_that_cannot_be_written_is_an_input_error_and_leaves_nothing(tmp_path, capsys):
    (tmp_path / "a-file").write_text("")
    out = tmp_path / "a-file" / "design.csv"  # inside a file: the folder cannot exist
    assert main(["doe", "lhs", "--factor", "x=0:1", "--n", "4", "--out", str(out)]) == 2
    assert f"doeflow: error: --out: cannot write {out} (" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]


def test_lhs_coded_on_stdout(capsys):
    assert main(["doe", "lhs", "--factor", "x=0:1", "--factor", "y=-5:5", "--n", "8", "--seed", "3", "--coded"]) == 0
    table = pd.read_csv(io.StringIO(capsys.readouterr().out))
    assert table.shape == (8, 2) and np.all(np.abs(table.to_numpy()) <= 1)
    assert main(["doe", "lhs", "--factor", "x=0:1", "--factor", "y=-5:5", "--n", "8", "--seed", "3", "--coded"]) == 0
    again = pd.read_csv(io.StringIO(capsys.readouterr().out))
    pd.testing.assert_frame_equal(table, again)


def test_a_discrete_factor_on_the_command_line_takes_only_its_levels(capsys):
    # As levels = [2, 4, 8] in a study file: an LHS of 9 runs puts three on each level.
    assert main(["doe", "lhs", "--factor", "n=2,4,8", "--factor", "w=0:1", "--n", "9", "--seed", "2"]) == 0
    table = pd.read_csv(io.StringIO(capsys.readouterr().out.split("#", 1)[0]))
    assert table["n"].value_counts().to_dict() == {2.0: 3, 4.0: 3, 8.0: 3}
    assert table["w"].between(0, 1).all() and table["w"].nunique() == 9


def test_a_study_files_design_is_the_one_its_run_uses(capsys):
    # The flagship's DOE: L27 columns 1, 2, 5, 9 at the three levels of Table 6-1.
    assert main(["doe", "--study", FLAGSHIP]) == 0
    captured = capsys.readouterr()
    table = pd.read_csv(io.StringIO(captured.out))
    assert list(table.columns) == ["k", "c", "b", "kt"] and len(table) == 27
    assert "# L27: 27 runs, columns 1, 2, 5, 9" in captured.err
    levels = {"k": [18000, 24000, 30000], "c": [600, 1200, 1800], "b": [5, 20, 35], "kt": [50000, 70000, 90000]}
    for name, values in levels.items():
        assert sorted(table[name].unique()) == values
    for a in levels:  # strength two: every pair of levels of every pair of factors, three times
        for b in levels:
            if a < b:
                assert table.groupby([a, b]).size().tolist() == [3] * 9
    # Its hold-out: the maximin LHS of 20 points from study.seed + 1, as doeflow doe builds it.
    assert main(["doe", "--study", FLAGSHIP, "--holdout"]) == 0
    holdout = pd.read_csv(io.StringIO(capsys.readouterr().out))
    assert main(["doe", "lhs", *FACTORS, "--n", "20", "--seed", "2", "--criterion", "maximin"]) == 0
    pd.testing.assert_frame_equal(holdout, pd.read_csv(io.StringIO(capsys.readouterr().out)))


def test_full_factorial_and_ccd(capsys):
    assert main(["doe", "full-factorial", "--factor", "a=0:1", "--factor", "b=0:1", "--levels", "3,2"]) == 0
    assert len(pd.read_csv(io.StringIO(capsys.readouterr().out))) == 6
    assert main(["doe", "ccd", *FACTORS, "--variant", "inscribed"]) == 0
    table = pd.read_csv(io.StringIO(capsys.readouterr().out))
    assert table["k"].between(18000, 30000).all() and len(table) == 25


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["doe", "L27", *FACTORS, "--n", "5"], "--n: does not apply to L27"),
        (["doe", "lhs", *FACTORS], "--n: lhs needs the number of points"),
        (["doe", "lhs", *FACTORS, "--n", "5", "--variant", "face"], "--variant: does not apply to lhs"),
        (["doe", "ccd", *FACTORS, "--seed", "1"], "--seed: does not apply to ccd"),
        (["doe", "lhs", *FACTORS, "--n", "5", "--model", "linear"], "--model: does not apply to lhs"),
        (["doe", "L27", *FACTORS, "--model", "cubic"], "--model: unknown value 'cubic'"),
        (["doe", "L27", *FACTORS, "--interaction-features", "k,c"], "--interaction-features: applies only with --model interaction"),
        (["doe", "L27", *FACTORS, "--model", "interaction", "--interaction-features", "k,z"], "'z' is not a factor"),
        (["doe", "L27", *FACTORS, "--columns", "1,2,3,4"], "rank 9 < 15 terms"),
        (["doe", "L9", *FACTORS], "15 terms"),
        (["doe", "lhs", "--factor", "k=5:1", "--n", "4"], "--factor k: must be < high"),
        (["doe", "lhs", "--factor", "k=a:b", "--n", "4"], "--factor k: LOW and HIGH must be numbers"),
        (["doe", "lhs", "--factor", "k", "--n", "4"], "--factor: expected NAME=LOW:HIGH"),
        (["doe", "lhs", "--factor", "n=2,x,8", "--n", "4"], "--factor n: LEVEL,LEVEL,... must be numbers"),
        (["doe", "lhs", "--factor", "n=2,2", "--n", "4"], "--factor n: "),
        (["doe", "lhs", "--factor", "k=0:1", "--factor", "k=0:2", "--n", "4"], "duplicate factor name 'k'"),
        (["doe", "lhs", "--factor", "k=0:1", "--n", "4", "--criterion", "best"], "--criterion: unknown value 'best'"),
        (["doe", "latin", "--factor", "k=0:1"], "KIND: unknown value 'latin'"),
        (["doe", "full-factorial", "--factor", "k=0:1", "--levels", "x"], "--levels: expected integers"),
        (["doe", "ccd", "--factor", "k=0:1"], "--factor: ccd needs at least 2 factors, got 1"),
        (["doe", "box-behnken", "--factor", "k=0:1", "--factor", "c=0:1"], "--factor: box-behnken needs at least 3 factors"),
        (["doe"], "KIND: give a design kind (L27 or another orthogonal array, lhs, full-factorial, ccd, box-behnken) "
                  "or --study STUDY.toml"),
        (["doe", FLAGSHIP], f"KIND: {FLAGSHIP} is a study file; give it as --study {FLAGSHIP}"),
        (["doe", "lhs", "--study", FLAGSHIP], "KIND: give a design kind or --study, not both"),
        (["doe", "--study", FLAGSHIP, "--n", "5"], "--n: does not apply with --study"),
        (["doe", "--study", FLAGSHIP, "--factor", "k=0:1"], "--factor: does not apply with --study"),
        (["doe", "lhs", "--factor", "k=0:1", "--n", "4", "--holdout"], "--holdout: applies only with --study"),
        (["doe", "--study", str(ROOT / "studies" / "quarter_car_adaptive.toml"), "--holdout"], "has no hold-out design"),
    ],
)
def test_flag_errors_exit_2(args, fragment):
    result = run_cli(*args)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert fragment in result.stderr, result.stderr
    assert result.stdout == ""


def test_runs_of_leverage_one_are_named_before_anything_is_simulated(capsys):
    # The full quadratic on L27: its D-optimal columns leave one run that the fit passes
    # through (leverage 1, from NumPy's pseudo-inverse here), so Q^2 cannot exist.
    study = str(ROOT / "studies" / "quarter_car_random_road.toml")
    assert main(["doe", "--study", study, "--coded"]) == 0
    captured = capsys.readouterr()
    U = pd.read_csv(io.StringIO(captured.out)).to_numpy()
    M = np.column_stack([np.ones(len(U))] + [U[:, i] for i in range(4)] + [U[:, i] ** 2 for i in range(4)]
                        + [U[:, i] * U[:, j] for i in range(4) for j in range(i + 1, 4)])
    hat = np.diag(M @ np.linalg.pinv(M))
    (run,) = np.flatnonzero(hat > 1 - 1e-9) + 1
    assert f"run(s) {run} of leverage 1 (no leave-one-out Q^2)" in captured.err
    assert main(["validate", study]) == 0
    assert (f"note: run(s) {run} of the DOE have leverage 1 for the quadratic (15 terms): its fit passes through "
            "them, so its leave-one-out Q^2 will be undefined; the hold-out design measures") in capsys.readouterr().out
    assert main(["validate", FLAGSHIP]) == 0  # the interaction form on the same array: no such run
    assert "leverage" not in capsys.readouterr().out
