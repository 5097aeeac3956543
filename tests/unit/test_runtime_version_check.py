"""The version warner: once per unexpected version, silent for the expected one, bounded."""

from __future__ import annotations

import logging

from services.runtime.version_check import VersionWarner


def test_one_warning_per_unexpected_version_and_a_bound(caplog) -> None:
    log = logging.getLogger("test.version_check")
    warner = VersionWarner("perception-a", "this goal flow", log, max_versions=3)
    with caplog.at_level(logging.WARNING, logger="test.version_check"):
        for version in ["perception-a", "", "perception-b", "perception-b", "perception-c"]:
            warner.check(version)
        assert [r.getMessage().split(",")[0] for r in caplog.records] == [
            "embedding from perception perception-b",
            "embedding from perception perception-c",
        ]
        caplog.clear()
        for k in range(1000):  # a sender inventing a version per message
            warner.check(f"made-up-{k}")
    assert len(warner.warned) == 3
    assert len(caplog.records) == 2  # the third version, then one "not warning about more"
    assert "not warning about more" in caplog.records[-1].getMessage()


def test_without_an_expected_version_nothing_is_checked(caplog) -> None:
    warner = VersionWarner("", "this cil head", logging.getLogger("test.version_check"))
    with caplog.at_level(logging.WARNING):
        warner.check("anything")
    assert not caplog.records and not warner.warned
