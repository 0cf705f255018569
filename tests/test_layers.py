"""No module imports from a layer above its own.

core <- world, agent, netem (pure classes) <- scenario, records (configuration, files) <-
wire and the Zenoh nodes <- launcher, sim and the batch runners <- cli. The pure packages
of the second layer do not import each other either. The test walks every module under
``fdi/`` with ``ast`` (function-level imports included).
"""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "fdi"

# (layer, module-name prefixes); a module belongs to the longest prefix that matches
LAYERS: list[tuple[int, tuple[str, ...]]] = [
    (0, ("fdi", "fdi.core")),
    (1, ("fdi.world", "fdi.agent", "fdi.netem")),
    (2, ("fdi.scenario", "fdi.monitor", "fdi.record", "fdi.runtime", "fdi.plot",
         "fdi.executor", "fdi.story")),
    (3, ("fdi.wire", "fdi.zenoh_util", "fdi.node_base", "fdi.router", "fdi.world.node",
         "fdi.agent.node", "fdi.netem.node", "fdi.recorder", "fdi.secure", "fdi.deploy")),
    (4, ("fdi.launcher", "fdi.sim", "fdi.campaign", "fdi.calibrate", "fdi.experiments")),
    (5, ("fdi.cli",)),
]
SIBLINGS = ("fdi.world", "fdi.agent", "fdi.netem")  # pure layer-1 packages


def layer_of(module: str) -> tuple[int, str]:
    best = (-1, "")
    for layer, prefixes in LAYERS:
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > len(best[1]):
                best = (layer, p)
    if best[0] < 0:
        raise AssertionError(f"{module} is in no layer: add it to LAYERS")
    return best


def module_name(path: Path, pkg: Path) -> str:
    rel = path.relative_to(pkg.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports(path: Path) -> list[tuple[int, str]]:
    """(line, imported fdi module) of every import in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("fdi")]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "fdi":  # from fdi import wire, launcher, ...
                out += [(node.lineno, f"fdi.{a.name}") for a in node.names]
            elif node.module.startswith("fdi."):
                out.append((node.lineno, node.module))
    return out


def violations(pkg: Path = PKG) -> list[str]:
    bad = []
    for path in sorted(pkg.rglob("*.py")):
        me = module_name(path, pkg)
        my_layer, my_group = layer_of(me)
        for line, target in imports(path):
            their_layer, their_group = layer_of(target)
            where = f"{path.relative_to(pkg.parent)}:{line}: {me} imports {target}"
            if their_layer > my_layer:
                bad.append(f"{where} (layer {my_layer} imports layer {their_layer})")
            elif my_layer == their_layer == 1 and my_group != their_group \
                    and my_group in SIBLINGS and their_group in SIBLINGS:
                bad.append(f"{where} (sideways between pure packages)")
    return bad


def test_no_module_imports_a_layer_above_its_own() -> None:
    bad = violations()
    assert not bad, "\n".join(bad)


def test_the_checker_finds_planted_violations(tmp_path: Path) -> None:
    pkg = tmp_path / "fdi"
    files = {
        "core/control.py": "def f():\n    from fdi.agent.agent import AgentGroup\n",
        "netem/relay.py": "from fdi.agent.agent import LinkDiag\n",
        "wire.py": "from fdi import launcher\n",
        "agent/node.py": "from fdi import wire\nfrom fdi.core.links import LinkDiag\n",
        "cli.py": "import fdi.sim\n",
    }
    for name, text in files.items():
        (pkg / name).parent.mkdir(parents=True, exist_ok=True)
        (pkg / name).write_text(text)
    bad = violations(pkg)
    assert len(bad) == 3, bad
    assert any("fdi.core.control imports fdi.agent.agent (layer 0 imports layer 1)" in b
               for b in bad)
    assert any("fdi.netem.relay imports fdi.agent.agent (sideways" in b for b in bad)
    assert any("fdi.wire imports fdi.launcher" in b for b in bad)
