"""The committed generated protobuf code matches a fresh generation from the .proto sources."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from protos import generate


def test_committed_generated_code_is_up_to_date():
    done = subprocess.run(
        [sys.executable, "-m", "protos.generate", "--check"],
        cwd=generate.REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr


def test_generation_is_deterministic_and_the_check_detects_edits(tmp_path):
    first = generate.generate(tmp_path / "a")
    second = generate.generate(tmp_path / "b")
    assert [p.name for p in first] == [p.name for p in second]
    assert generate.compare(first[0].parent, second[0].parent) == []

    edited = tmp_path / "edited"
    shutil.copytree(first[0].parent, edited)
    target = edited / "control_pb2.py"
    target.write_text(target.read_text() + "\n# local edit\n")
    (edited / "header_pb2.pyi").unlink()
    (edited / "old_pb2.py").write_text("")
    problems = generate.compare(first[0].parent, edited)
    assert any(p.startswith("differs: control_pb2.py") for p in problems)
    assert "missing (not committed): header_pb2.pyi" in problems
    assert "stale (no .proto source generates it): old_pb2.py" in problems


@pytest.mark.parametrize("source", generate.proto_sources())
def test_every_source_declares_the_package_and_documents_the_rules(source):
    text = (generate.REPO_ROOT / source).read_text()
    assert 'syntax = "proto3";' in text and "package dgp.v1;" in text
    assert "renumber" in text  # the "never renumber, deprecate with reserved" note


def test_generated_modules_import_by_package_path():
    from protos.dgp.v1 import control_pb2, header_pb2

    assert (
        control_pb2.Control.DESCRIPTOR.fields_by_name["header"].message_type is header_pb2.Header.DESCRIPTOR
    )
    assert control_pb2.DESCRIPTOR.name == "protos/dgp/v1/control.proto"
