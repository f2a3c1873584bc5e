"""`s2hwm oracle`, `s2hwm render` and `s2hwm bench env`."""

from __future__ import annotations

import json

import pytest

from s2hwm.cli import main


def _last_json(capsys):
    out = capsys.readouterr().out.strip().splitlines()
    return json.loads(out[-1])


def test_oracle_command_with_video(tmp_path, capsys):
    video = tmp_path / "oracle.mp4"
    rc = main(
        ["oracle", "--setting", "single", "--episodes", "1", "--seed", "2", "--video", str(video)]
    )
    assert rc == 0
    result = _last_json(capsys)
    assert result["setting"] == "single" and result["episodes"] == 1
    assert result["success_rate"] == 1.0 and 50 < result["mean_steps"] < 300
    assert video.stat().st_size > 10_000


def test_oracle_command_bad_setting(capsys):
    assert main(["oracle", "--setting", "triple", "--episodes", "1"]) == 2
    assert "unknown setting 'triple'" in capsys.readouterr().err


def test_render_command(tmp_path, capsys):
    assert main(["render", "--setting", "single", "--seed", "1", "--out", str(tmp_path)]) == 0
    result = _last_json(capsys)
    assert result["is_success"] and result["snapshots"] >= 5
    names = {p.name for p in tmp_path.iterdir()}
    for suffix in ("dsa0", "dsa1", "dsa2", "dsa3", "rgb64", "rgb256"):
        assert f"000_approach-source_{suffix}.png" in names


def test_render_command_negative_seed(tmp_path, capsys):
    out = tmp_path / "imgs"
    assert main(["render", "--seed", "-1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "s2hwm render: error: --seed -1 is negative; allowed: an integer >= 0" in err
    assert "Traceback" not in err and not out.exists()


@pytest.mark.parametrize("obs", ["state", "dsa4"])
def test_bench_env_command(obs, capsys):
    assert main(["bench", "env", "--obs", obs, "--steps", "30", "--resets", "2"]) == 0
    result = _last_json(capsys)
    assert result["obs"] == obs and result["steps_per_s"] > 0 and result["reset_s"] > 0


def test_bench_without_subcommand(capsys):
    assert main(["bench"]) == 2
    assert "env" in capsys.readouterr().out
