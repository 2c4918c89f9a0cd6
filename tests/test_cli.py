"""Bad command-line input ends in one line and exit 2, before any long computation."""

import pytest

from jaxgrasp import cli, commands
from jaxgrasp.errors import ParameterError

CHROMOSOME = "0,0,0,0,0,0,0"


@pytest.fixture
def no_problem(monkeypatch):
    """Fails the test if a command gets as far as building its problem (a long compile)."""
    def fail(*args, **kw):
        raise AssertionError("the problem was built before the input was checked")

    monkeypatch.setattr(commands, "build_problem", fail)


def _error(capsys, argv) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize("argv", [
    ["evaluate", "--chromosome", "nan,0,0,0,0,0,0"],
    ["evaluate", "--chromosome", CHROMOSOME, "--pose", "0,0,inf,1,0,0,0"],
    ["plan", "--axis", "nan,0,1"],
])
def test_non_finite_numbers_are_refused_by_the_parser(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    assert "expected finite numbers" in capsys.readouterr().err


def test_outputs_are_checked_before_the_work(tmp_path, capsys, no_problem):
    assert "is a folder" in _error(capsys, ["synth", "--out", str(tmp_path)])
    a_file = tmp_path / "taken"
    a_file.write_text("")
    assert "not a folder" in _error(capsys, ["plan", "--out", str(a_file)])


@pytest.mark.parametrize("argv, message", [
    (["plan", "--axis", "0,0,0"], "axis"),
    (["plan", "--angle", "10", "--step", "0"], "step"),
    (["plan", "--task", "translate", "--direction", "0,0,0"], "direction"),
    (["evaluate", "--object", "part.stl", "--radius", "0.01", "--chromosome", CHROMOSOME],
     "do not apply to a mesh"),
    (["evaluate", "--object", "box", "--edge-margin", "-0.001", "--chromosome", CHROMOSOME],
     "edge_margin"),
    (["synth", "--pop", "1"], "--pop"),
])
def test_bad_options_are_one_line_errors_before_the_problem(capsys, no_problem, argv, message):
    assert message in _error(capsys, argv)


@pytest.mark.parametrize("pop", [2, 3, 4, 24])
def test_small_populations_give_a_valid_ga(pop):
    config = commands._ga_config(cli.build_parser().parse_args(["synth", "--pop", str(pop)]))
    assert config.pop_size == pop and 2 <= config.n_parents <= pop


def test_edge_margin_defaults_follow_the_shape():
    from jaxgrasp import objects

    kinds = lambda obj: obj.forbidden.kinds
    cylinder = objects.with_default_regions(objects.make_object("cylinder"))
    assert kinds(cylinder) == ("caps",)
    assert kinds(objects.with_default_regions(objects.make_object("box"))) == ("edges",)
    assert kinds(objects.with_default_regions(objects.make_object("sphere"))) == ()
    assert kinds(objects.with_default_regions(objects.make_object("box"), edge_margin=0)) == ()
    with pytest.raises(ParameterError, match="edge_margin"):
        objects.with_default_regions(objects.make_object("box"), edge_margin=float("nan"))
