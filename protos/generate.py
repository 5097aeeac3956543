"""Regenerate (or check) the committed Python code for the ``protos/dgp/v1/*.proto`` sources.

Usage::

    python -m protos.generate          # rewrite protos/dgp/v1/*_pb2.py and *_pb2.pyi
    python -m protos.generate --check  # generate into a temporary folder and fail on any difference

Generation runs ``grpc_tools.protoc`` (the version pinned in ``pyproject.toml``) from the
repository root with ``-I .``, so a source imports another as ``"protos/dgp/v1/header.proto"``
and the generated modules import each other as ``protos.dgp.v1.header_pb2``. The sources are
passed in sorted order and nothing else varies between runs, so the output is a pure function of
the sources and the protoc version.
"""

from __future__ import annotations

import argparse
import difflib
import filecmp
import shutil
import sys
import tempfile
from pathlib import Path

__all__ = ["REPO_ROOT", "PROTO_DIR", "proto_sources", "generate", "compare", "main"]

REPO_ROOT = Path(__file__).resolve().parent.parent
"""The repository root (the folder holding ``protos/``)."""
PROTO_DIR = REPO_ROOT / "protos" / "dgp" / "v1"
"""Folder of the ``.proto`` sources and their generated modules."""
_GENERATED_SUFFIXES = ("_pb2.py", "_pb2.pyi")


def proto_sources(root: Path = REPO_ROOT) -> list[str]:
    """The ``.proto`` sources, as sorted paths relative to ``root``."""
    return sorted(p.relative_to(root).as_posix() for p in (root / "protos" / "dgp" / "v1").glob("*.proto"))


def _generated_files(folder: Path) -> dict[str, Path]:
    return {
        p.name: p
        for p in sorted(folder.iterdir())
        if p.is_file() and any(p.name.endswith(s) for s in _GENERATED_SUFFIXES)
    }


def generate(out_root: Path, root: Path = REPO_ROOT) -> list[Path]:
    """Run protoc on every source under ``root``, writing ``<out_root>/protos/dgp/v1/*_pb2.py(i)``.

    Returns the generated files, sorted. Raises ``RuntimeError`` when protoc fails.
    """
    from grpc_tools import protoc  # dev dependency; imported only when generating

    out_root.mkdir(parents=True, exist_ok=True)
    sources = proto_sources(root)
    if not sources:
        raise RuntimeError(f"no .proto sources under {root / 'protos/dgp/v1'}")
    args = [
        "grpc_tools.protoc",
        f"-I{root}",
        f"--python_out={out_root}",
        f"--pyi_out={out_root}",
        *(str(root / s) for s in sources),  # protoc maps them to "protos/dgp/v1/<name>.proto"
    ]
    status = protoc.main(args)
    if status != 0:
        raise RuntimeError(f"protoc failed with status {status}: {' '.join(args)}")
    return sorted(_generated_files(out_root / "protos" / "dgp" / "v1").values())


def compare(expected_dir: Path, actual_dir: Path) -> list[str]:
    """Differences between the generated files of two folders, as human-readable lines.

    An empty list means both folders hold the same ``*_pb2.py`` / ``*_pb2.pyi`` files with the
    same bytes. ``expected_dir`` is the fresh generation, ``actual_dir`` the committed one.
    """
    expected, actual = _generated_files(expected_dir), _generated_files(actual_dir)
    problems: list[str] = []
    for name in sorted(expected.keys() - actual.keys()):
        problems.append(f"missing (not committed): {name}")
    for name in sorted(actual.keys() - expected.keys()):
        problems.append(f"stale (no .proto source generates it): {name}")
    for name in sorted(expected.keys() & actual.keys()):
        if filecmp.cmp(expected[name], actual[name], shallow=False):
            continue
        diff = list(
            difflib.unified_diff(
                actual[name].read_text().splitlines(),
                expected[name].read_text().splitlines(),
                fromfile=f"committed/{name}",
                tofile=f"generated/{name}",
                lineterm="",
                n=1,
            )
        )
        changed = sum(1 for line in diff if line[:1] in "+-" and line[:3] not in ("+++", "---"))
        problems.append(f"differs: {name} ({changed} changed lines)")
        problems.extend("    " + line[:200] for line in diff[:12])
    return problems


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m protos.generate``; returns the process exit status."""
    parser = argparse.ArgumentParser(prog="python -m protos.generate", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--check",
        action="store_true",
        help="generate into a temporary folder and exit 1 if the committed files differ",
    )
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="dgp-protos-") as tmp:
        fresh = generate(Path(tmp))
        fresh_dir = Path(tmp) / "protos" / "dgp" / "v1"
        if args.check:
            problems = compare(fresh_dir, PROTO_DIR)
            if problems:
                print("generated protobuf code is out of date; run `make protos`:", file=sys.stderr)
                for line in problems:
                    print("  " + line, file=sys.stderr)
                return 1
            print(f"protos up to date ({len(fresh)} generated files)")
            return 0
        for stale in _generated_files(PROTO_DIR).keys() - {p.name for p in fresh}:
            (PROTO_DIR / stale).unlink()
        for path in fresh:
            shutil.copyfile(path, PROTO_DIR / path.name)
        print(f"wrote {len(fresh)} files to {PROTO_DIR.relative_to(REPO_ROOT)}")
        return 0


if __name__ == "__main__":
    sys.exit(main())
