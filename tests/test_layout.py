"""The package's shape: each module imports only modules on its floor or below, no import circles, and the
public names keep the import paths they had before ``cdp.inference`` was split out of ``cdp.modules``."""
import ast
import importlib
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "cdp"

# Lowest first. A module may import modules of its own floor or a lower one, never a higher one, not even
# lazily inside a function (what a lower floor needs of a higher one, the higher one hands it).
FLOORS = [
    ("cdp.config", "cdp.folders", "cdp.normalizer", "cdp.runtime", "cdp.inference", "cdp.pretrained"),
    ("cdp.modules", "cdp.envs"),
    ("cdp.data",),
    ("cdp.policy",),
    ("cdp.actor",),
    ("cdp.export", "cdp.evaluate", "cdp.diagnose", "cdp.runner"),
    ("cdp.train",),
    ("cdp.cli", "cdp.__main__", "cdp"),
]


def floor(module: str) -> int:
    best = None  # the longest prefix that names a floor: cdp.data.storage is cdp.data's, cdp itself the top
    for level, names in enumerate(FLOORS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and (best is None or len(name) > len(best[1])):
                best = (level, name)
    assert best is not None, f"{module}: give it a floor in tests/test_layout.py"
    return best[0]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> set:
    """The cdp modules ``path`` imports, anywhere in it (top level or inside a function)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = package.split(".")[:len(package.split(".")) - node.level + 1] if node.level else []
            target = ".".join(base + ([node.module] if node.module else []))
            if not target.startswith("cdp"):
                continue
            if node.module is None:  # from . import runtime: the submodules by name
                found |= {f"{target}.{a.name}" for a in node.names}
            else:
                found.add(target)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name == "cdp" or a.name.startswith("cdp.")}
    return found - {name}


GRAPH = {module_name(p): imports(p) for p in SRC.rglob("*.py")}


def test_no_module_imports_one_above_it():
    up = [f"{m} (floor {floor(m)}) imports {t} (floor {floor(t)})" for m, targets in sorted(GRAPH.items())
          for t in sorted(targets) if floor(t) > floor(m)]
    assert not up, "\n".join(up)


def test_the_floor_check_sees_a_lazy_import_inside_a_function(tmp_path):
    bad = tmp_path / "cdp" / "modules" / "late.py"
    bad.parent.mkdir(parents=True)
    bad.write_text("def f():\n    from ..policy import CausalDiffusionPolicy\n    return CausalDiffusionPolicy\n")
    global SRC
    old, SRC = SRC, tmp_path / "cdp"
    try:
        assert imports(bad) == {"cdp.policy"} and floor("cdp.policy") > floor(module_name(bad))
    finally:
        SRC = old


def test_no_import_circle():
    def reachable(start):
        seen, todo = set(), [start]
        while todo:
            for t in GRAPH.get(todo.pop(), ()):
                # A package's __init__ importing its own submodules is how packages are made, not a circle,
                # unless the submodule imports the package back.
                if t not in seen:
                    seen.add(t)
                    todo.append(t)
        return seen

    circles = [m for m in GRAPH if m in reachable(m)]
    assert not circles, f"modules on an import circle: {sorted(circles)}"


@pytest.mark.parametrize("path, names", [
    ("cdp", ["CDPConfig", "CausalDiffusionPolicy", "CDPActor", "PolicyRunner", "export_policy"]),
    ("cdp.modules", ["DiffusionSampler", "NoiseSchedule", "busy_core", "choose_threads", "initial_noise",
                     "steady_ar_step", "CausalActionTransformer", "StateEncoder"]),
    ("cdp.modules.diffusion", ["DiffusionSampler", "NoiseSchedule", "busy_core", "choose_threads", "initial_noise",
                               "steady_ar_step", "isa_caps", "usable_cores", "AUTOTUNE", "cpp_gemm_template"]),
    ("cdp.inference", ["busy_core", "choose_threads", "steady_ar_step", "isa_caps", "usable_cores", "AUTOTUNE",
                       "cpp_gemm_template", "stale_patches", "PATCHES"]),
    ("cdp.export", ["export_policy"]),
])
def test_public_names_import_from_their_old_and_new_paths(path, names):
    module = importlib.import_module(path)
    missing = [n for n in names if not hasattr(module, n)]
    assert not missing, f"{path} lacks {missing}"
    if path == "cdp.modules.diffusion":  # the same objects, not copies
        from cdp import inference
        assert module.steady_ar_step is inference.steady_ar_step and module.busy_core is inference.busy_core
