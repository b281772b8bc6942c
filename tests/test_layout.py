"""The package's layers: every import of a lerobot_maseil module runs to its own layer or one below.

    0  the package face (version) and bayes/ (the maths, pure torch)
    1  the utilities, one concept each (io_utils, dataset_checks, networks, ...)
    2  policy/, baselines/, kitchen/, pusht/, demos/
    3  segment_dataset (the segmentation stage, over the policy)
    4  tools/ (the commands), experiments/, plugin (what LeRobot discovers)

Read from the source (every import statement, function-level ones included), so an import that hides an
upward arrow inside a function fails here too. Packages of one layer do not import each other, except the
utilities and the top layer's.
"""

import ast
from pathlib import Path

import lerobot_maseil

PACKAGE = Path(lerobot_maseil.__file__).parent
LAYERS = {
    "": 0,
    "bayes": 0,
    **dict.fromkeys(
        (
            "io_utils",
            "dataset_checks",
            "ground_truth",
            "normalization",
            "command_line",
            "plotting",
            "networks",
            "fast_windows",
            "recording",
            "synthetic",
        ),
        1,
    ),
    **dict.fromkeys(("policy", "baselines", "kitchen", "pusht", "demos"), 2),
    "segment_dataset": 3,
    **dict.fromkeys(("tools", "experiments", "plugin"), 4),
}
SHARED_LAYERS = (1, 4)  # layers whose units may import each other
# Renamed for one release (README, Architecture): each imports its new module under the old name.
ALIASES = {"kitchen/protocol.py", "kitchen/benchmark.py", "policy/adapt_command.py"}
# Libraries whose `python -m` command moved to tools/ (README, Architecture): for one release the old
# `python -m` name still runs the tool, from the library's `if __name__ == "__main__":` block alone.
MAIN_ALIASES = {
    "kitchen/record_expert.py": "lerobot_maseil.tools.kitchen_record",
    "pusht/dataset.py": "lerobot_maseil.tools.pusht_record",
    "demos/toy_dataset.py": "lerobot_maseil.tools.toy_dataset",
}


def _unit(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _main_block_lines(path: Path) -> set[int]:
    """The lines of the module's top-level `if __name__ == "__main__":` blocks."""
    lines = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.If) and ast.unparse(node.test).replace("'", '"') == '__name__ == "__main__"':
            lines.update(range(node.lineno, node.end_lineno + 1))
    return lines


def _imports(path: Path) -> list[tuple[int, str]]:
    module = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__")
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
            targets = [".".join([*base, node.module] if node.module else base) if node.level else node.module or ""]
        elif isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        else:
            continue
        found += [(node.lineno, t) for t in targets if t == "lerobot_maseil" or t.startswith("lerobot_maseil.")]
    return found


def test_every_import_runs_to_its_own_layer_or_below():
    upward = []
    files = sorted(PACKAGE.rglob("*.py"))
    assert len(files) > 50  # the whole package is read
    for path in files:
        name = str(path.relative_to(PACKAGE))
        if name in ALIASES:
            continue
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        source = _unit(".".join(("lerobot_maseil", *parts)).removesuffix(".__init__"))
        assert source in LAYERS, f"{name}: a unit with no layer; add it to LAYERS"
        imports = _imports(path)
        if name in MAIN_ALIASES:
            main_block = _main_block_lines(path)
            aliased = [target for line, target in imports if line in main_block]
            assert aliased == [MAIN_ALIASES[name]], f"{name}: its __main__ block must run {MAIN_ALIASES[name]} alone"
            imports = [(line, target) for line, target in imports if line not in main_block]
        for line, target in imports:
            unit = _unit(target)
            assert unit in LAYERS, f"{name}:{line} imports {target}, a unit with no layer"
            here, there = LAYERS[source], LAYERS[unit]
            if there > here or (there == here and unit != source and here not in SHARED_LAYERS and unit):
                upward.append(f"{name}:{line} ({source}, layer {here}) imports {target} (layer {there})")
    assert not upward, "imports that run back up:\n" + "\n".join(upward)
