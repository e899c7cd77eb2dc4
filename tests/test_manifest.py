"""Manifests of multi-file outputs: each listed file checked against its SHA-256."""

import hashlib

import pytest

from flowbelief.manifest import ManifestError, changed_files, check_manifest, manifest_entries


def test_a_manifest_lists_each_file_once_and_checks_it(tmp_path):
    (tmp_path / "figures").mkdir()
    (tmp_path / "report.md").write_text("report\n")
    (tmp_path / "figures" / "a.png").write_bytes(b"\x89PNG")
    entries = manifest_entries(tmp_path, ["report.md", "figures/a.png", "report.md"])
    assert list(entries) == ["figures/a.png", "report.md"]
    assert entries["report.md"] == "sha256:" + hashlib.sha256(b"report\n").hexdigest()
    check_manifest(tmp_path, entries)
    assert changed_files(tmp_path, entries) == {}


def test_a_changed_missing_or_replaced_file_is_named(tmp_path):
    for name in ("a", "b", "c"):
        (tmp_path / name).write_text(name)
    entries = manifest_entries(tmp_path, ["a", "b", "c"])
    (tmp_path / "a").write_text("a, from a later invocation")
    (tmp_path / "b").unlink()
    (tmp_path / "c").unlink()
    (tmp_path / "c").mkdir()
    changed = changed_files(tmp_path, entries)
    assert changed == {"a": "sha256:" + hashlib.sha256(b"a, from a later invocation")
                       .hexdigest(), "b": "missing", "c": "not a regular file"}
    with pytest.raises(ManifestError, match=r"/a: differs from the file the run wrote"):
        check_manifest(tmp_path, entries, what="the run")
    (tmp_path / "a").write_text("a")
    with pytest.raises(ManifestError, match=r"/b: missing, but the run lists it"):
        check_manifest(tmp_path, entries, what="the run")
