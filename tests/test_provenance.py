"""sbev.provenance: package versions and the checkout's commit, as artifacts record them."""

import subprocess

import cv2
import numpy as np

from sbev import provenance


def _git(root, *args):
    return subprocess.run(
        ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(root), *args],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()


def test_software_names_the_installed_versions():
    got = provenance.software()
    assert got["numpy"] == np.__version__
    assert got["opencv"].startswith(cv2.__version__)  # the wheel adds a build number
    assert got["cpu_count"] >= 1 and got["python"].count(".") == 2


def test_the_cpu_is_named_with_the_vector_extensions_that_pick_kernels(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text(
        "processor\t: 0\nmodel name\t: AMD EPYC 9654\nflags\t\t: fpu sse4_2 avx avx2 fma avx512f\n\n"
        "processor\t: 1\nmodel name\t: AMD EPYC 9654\nflags\t\t: fpu\n"
    )
    assert provenance.cpu(info) == {
        "model": "AMD EPYC 9654",
        "simd": ["sse4_2", "avx", "avx2", "fma", "avx512f"],
    }
    missing = provenance.cpu(tmp_path / "none")  # not Linux: named by the platform, no flags
    assert missing["simd"] == [] and missing["model"]
    assert provenance.software()["cpu"]["model"]


def test_a_missing_package_is_said_to_be_missing(monkeypatch):
    monkeypatch.setitem(provenance._DISTRIBUTIONS, "nothing", ("no-such-distribution-sbev",))
    assert provenance.package_version("nothing") == provenance.NOT_INSTALLED


def test_commit_of_a_checkout_and_of_its_changed_tree(tmp_path):
    assert provenance.git_commit(tmp_path) is None  # not a checkout
    _git(tmp_path, "init", "-q")
    (tmp_path / "a.txt").write_text("one\n")
    _git(tmp_path, "add", "a.txt")
    _git(tmp_path, "commit", "-q", "-m", "one")
    head = _git(tmp_path, "rev-parse", "HEAD")
    (tmp_path / "new.txt").write_text("untracked files leave the tree clean\n")
    assert provenance.git_commit(tmp_path) == head
    (tmp_path / "a.txt").write_text("two\n")
    assert provenance.git_commit(tmp_path) == f"{head}-dirty"
