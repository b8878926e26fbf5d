"""Every registered solver method implements the SolverMethod protocol; wrong names list the valid ones."""
import pytest

from phev_ocp.errors import InputError
from phev_ocp.registry import SOLVERS, SolverMethod, load_plugins

load_plugins()


@pytest.mark.parametrize("name", SOLVERS.names())
def test_every_solver_method_implements_the_protocol(name):
    cls = SOLVERS.get(name)
    method = cls.from_options({}, f"<{name} defaults>")
    assert isinstance(method, SolverMethod)
    assert callable(type(method).from_options)


def test_the_registry_holds_the_shipped_methods():
    assert {"dp", "nlp-relaxed", "nlp-rounded", "minlp"} <= set(SOLVERS.names())


def test_a_wrong_name_lists_the_valid_ones():
    with pytest.raises(InputError) as e:
        SOLVERS.get("no-such-method", "solvers/x.yaml", "method")
    assert "dp" in str(e.value) and "solvers/x.yaml" in str(e.value)


def test_every_command_implements_the_protocol_and_has_a_parser():
    from phev_ocp.cli import build_parser
    from phev_ocp.registry import COMMANDS, Command, load_commands

    load_commands()
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for name in COMMANDS.names():
        assert isinstance(COMMANDS.get(name), Command), name
        assert name in sub.choices, name
