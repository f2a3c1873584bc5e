"""The repository's own rules, checked on its files: a plain-PyTorch core, import contracts,
and docs and sources that stand alone."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "s2hwm"


def _texts(*folders: Path, suffixes=(".py", ".md")):
    for folder in folders:
        for path in sorted(folder.rglob("*")):
            if path.suffix in suffixes and path.is_file():
                yield path, path.read_text(errors="replace")


def test_the_core_holds_no_native_code_and_no_build_at_import():
    native = [p for p in SRC.rglob("*") if p.suffix in {".cpp", ".cc", ".h", ".cu", ".c"}]
    assert not native, f"native sources in the core: {native}"
    for path, text in _texts(SRC, suffixes=(".py",)):
        assert "cpp_extension" not in text, path
        assert "S2HWM_FUSED" not in text, path


def test_model_code_has_no_device_or_cpu_feature_dispatch():
    """world_model/, events/ and agents/ read like the equations: no module-level switches and
    no branching on CPU features (the same maths on every device)."""
    banned = re.compile(r"cpu_capability|avx|amx|mkldnn|is_autocast_enabled|\.device\.type ==")
    for folder in ("world_model", "events", "agents", "nets"):
        for path, text in _texts(SRC / folder, suffixes=(".py",)):
            assert not banned.search(text), f"{path}: {banned.search(text).group(0)}"
            flags = re.findall(r"^[A-Z_]{3,} = (?:True|False)\b", text, flags=re.M)
            assert not flags, f"{path}: module-level switches {flags}"


def test_no_file_refers_outside_the_repository_or_to_a_lab_journal():
    folders = [SRC, ROOT / "docs", ROOT / "tests", ROOT / "bench"]
    pattern = re.compile(r"DESIGN\.md|\.\./shared|shared/reference|[Ss]ession [0-9]|s2hwm-paper")
    hits = []
    for path, text in _texts(*folders):
        if path == Path(__file__).resolve():
            continue
        for n, line in enumerate(text.splitlines(), 1):
            if pattern.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()[:80]}")
    assert not hits, "\n".join(hits)


def test_bench_readme_is_one_page():
    assert (ROOT / "bench" / "README.md").stat().st_size < 10 * 1024


@pytest.mark.skipif(shutil.which("lint-imports") is None, reason="import-linter not installed")
def test_import_contracts_hold():
    out = subprocess.run(["lint-imports"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-3000:]
