"""Progress on long work: redrawn in place on a terminal, plain lines in a log."""

import subprocess
import sys

from conftest import run_cli


def test_a_log_gets_a_few_whole_lines_not_every_redraw(tmp_path):
    p = run_cli("record", "dqn", "--map", "barto-small", "--episodes", "2000",
                "--eval-episodes", "20", "--settings", "NS-ZV-D", "--root", tmp_path / "r",
                home=tmp_path)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "\r" not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert 2 <= len(lines) <= 8, lines  # a start and an end line per bar (under 30 s)
    assert any("2000/2000" in ln and "ep/s" in ln for ln in lines), lines


def test_a_loop_recorded_through_record_episodes_shows_its_progress(tmp_path):
    program = (
        "import sys, numpy as np, racelog\n"
        "from racelog.model.env import RacetrackEnv\n"
        "rng = np.random.default_rng(0)\n"
        "env = RacetrackEnv('barto-small', 'RS-N')\n"
        "with racelog.RecordEpisodes(env, sys.argv[1], 'g') as env:\n"
        "    for e in range(50):\n"
        "        env.reset(seed=e)\n"
        "        while not any(env.step(int(rng.integers(9)))[2:4]):\n"
        "            pass\n"
    )  # fmt: skip
    p = subprocess.run([sys.executable, "-c", program, str(tmp_path)], capture_output=True,
                       text=True)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "record g: 50ep" in p.stderr and "ep/s" in p.stderr, p.stderr
