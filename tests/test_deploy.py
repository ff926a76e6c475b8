"""The deploy files cannot run here (no container engine, no cluster); their zenpref command
lines must at least be ones the real CLI accepts."""

import shlex
from pathlib import Path

import pytest
import typer
import yaml

from zenpref.runtime.cli import app

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
COMMAND = typer.main.get_command(app)


def accepts(args):
    """Parse (not run) a zenpref command line with the real CLI."""
    name, *rest = args
    sub = COMMAND.commands.get(name)
    assert sub is not None, f"no zenpref command {name!r}"
    sub.make_context(name, list(rest), resilient_parsing=False)


def compose_commands():
    spec = yaml.safe_load((DEPLOY / "docker-compose.yml").read_text())
    return {name: svc["command"] for name, svc in spec["services"].items()}


def k8s_commands():
    out = {}
    for doc in yaml.safe_load_all((DEPLOY / "k8s" / "zenpref.yaml").read_text()):
        if doc and doc["kind"] == "Deployment":
            container = doc["spec"]["template"]["spec"]["containers"][0]
            out[doc["metadata"]["name"]] = container["args"]
    return out


@pytest.mark.parametrize(("name", "args"), sorted(compose_commands().items()))
def test_compose_service_commands_parse(name, args):
    accepts(args)


@pytest.mark.parametrize(("name", "args"), sorted(k8s_commands().items()))
def test_kubernetes_container_args_parse(name, args):
    accepts(args)


def test_every_role_is_deployed_and_exactly_one_actor_evaluates():
    for commands in (compose_commands(), k8s_commands()):
        roles = [args[0] for args in commands.values()]
        assert {"router", "learner", "reward", "oracle", "actor"} <= set(roles)
        assert sum("--eval" in args for args in commands.values()) == 1


def test_slurm_script_zenpref_lines_parse():
    lines = []
    text = (DEPLOY / "slurm" / "zenpref.sbatch").read_text().replace("\\\n", " ")
    for line in text.splitlines():
        if '"$ZENPREF"' in line:
            words = shlex.split(line.split('"$ZENPREF"', 1)[1].split("&")[0])
            lines.append([w.replace("$RUN_DIR", "runs/x").replace("$ROUTER", "tcp/h:7447") for w in words])
    roles = {words[0] if words[0] != "$role" else "learner" for words in lines}
    assert {"router", "learner", "reward", "actor"} <= roles
    for words in lines:
        accepts(["learner" if words[0] == "$role" else words[0], *words[1:]])


def test_every_deployed_role_uses_the_secure_profile_over_tls():
    for commands in (compose_commands(), k8s_commands()):
        for name, args in commands.items():
            assert "--secure" in args, name
            endpoints = [args[i + 1] for i, a in enumerate(args) if a in ("--connect", "--listen")]
            assert endpoints and all(e.startswith("tls/") for e in endpoints), (name, endpoints)
    spec = yaml.safe_load((DEPLOY / "docker-compose.yml").read_text())
    for name, svc in spec["services"].items():  # each container holds its own identity only
        identity = "router" if name == "router" else svc["command"][0] if name != "evaluator" else "actor"
        assert all(s == "ca.pem" or s.startswith(identity) or s == "credentials.txt" for s in svc["secrets"])
