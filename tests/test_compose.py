"""docker-compose.yml: the eclipse/zenoh router plus our nodes as clients, each running a real
command of ours that our own argument parsers accept; the Dockerfile builds every package."""

import importlib
import re
import tomllib
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


@pytest.fixture(scope="module")
def scripts() -> dict[str, str]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]


def _parse(scripts: dict[str, str], command: list[str]):
    """Parse a service command with the console script's own parser (SystemExit = rejected)."""
    module = importlib.import_module(scripts[command[0]].split(":")[0])
    return module.build_parser().parse_args(command[1:])


def test_router_is_eclipse_zenoh_and_listens_for_the_nodes(compose):
    router = compose["services"]["router"]
    assert router["image"].startswith("eclipse/zenoh")
    assert "--no-multicast-scouting" in router["command"]
    port = router["command"][router["command"].index("--listen") + 1].rsplit(":", 1)[1]
    # published to this host's loopback only
    assert all(p.startswith("127.0.0.1:") for p in router.get("ports", []))
    assert port == "7447"


def test_every_node_runs_a_real_command_of_ours_as_a_client_of_the_router(compose, scripts):
    services = {k: v for k, v in compose["services"].items() if k != "router"}
    seen = set()
    for name, svc in services.items():
        cmd = svc["command"]
        assert cmd[0] in scripts, f"{name}: {cmd[0]} is not one of our console scripts {sorted(scripts)}"
        args = _parse(scripts, cmd)                       # raises SystemExit on an unknown option
        assert args.mode == "client" and args.connect == ["tcp/router:7447"], name
        assert "router" in svc.get("depends_on", []), name
        seen.add((cmd[0], cmd[1]))
        if cmd[0] == "collect":
            assert args.from_zenoh == "panda/**" and str(args.out).startswith("/data/")
        if cmd[0] == "serve":
            assert str(args.model).startswith("/data/")
    assert {("sim", "run"), ("serve", "start"), ("collect", "record")} <= seen
    images = {svc.get("image") for svc in services.values()}
    assert len(images) == 1 and any(svc.get("build") == "." for svc in services.values())


def test_a_wrong_option_would_be_caught(scripts):
    """The check above can fail: a misspelt option is rejected by our parser."""
    with pytest.raises(SystemExit):
        _parse(scripts, ["sim", "run", "--lockstpe"])


def test_dockerfile_installs_every_package(scripts):
    text = (ROOT / "Dockerfile").read_text()
    include = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    packages = [pattern.rstrip("*") for pattern in include]      # "sim*": sim and its sub-packages
    assert set(packages) == {"sim", "collect", "learn", "serve"}
    for pkg in packages:
        assert re.search(rf"^COPY {pkg} \./{pkg}$", text, re.M), f"Dockerfile does not copy {pkg}"
    assert "pip install --no-cache-dir ." in text and "torch==2.13.0" in text
    # the compiled query is built in the image, not skipped for want of a compiler
    assert re.search(r"^COPY pyproject\.toml setup\.py \./$", text, re.M) and re.search(r"apt-get install .*\bgcc\b", text)
