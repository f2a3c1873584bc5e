"""The package data ships every source the C++ extension is built from at first use."""

import fnmatch
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_package_data_covers_every_extension_source():
    with open(ROOT / "pyproject.toml", "rb") as f:
        globs = tomllib.load(f)["tool"]["setuptools"]["package-data"]["s2hwm.nets"]
    nets = ROOT / "src" / "s2hwm" / "nets"
    sources = sorted(p.relative_to(nets).as_posix() for p in (nets / "csrc").iterdir())
    assert sources, "no extension sources found"
    missing = [s for s in sources if not any(fnmatch.fnmatch(s, g) for g in globs)]
    assert not missing, f"not in pyproject's package-data for s2hwm.nets: {missing}"
