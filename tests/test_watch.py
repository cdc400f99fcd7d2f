"""`watch` and `--live` where no viewer can be spawned: one line, at once, nothing recorded."""

import os


def _no_display() -> dict:
    return {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}


def test_watch_without_a_display_ends_in_one_line(recorded, cli, tmp_path):
    root, rec, _ = recorded
    # the timeout guards against the old hang (a viewer waited for for good), not a timing
    p = cli("watch", rec.run_id, "--root", root, env=_no_display(), home=tmp_path, timeout=600)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    (line,) = p.stderr.strip().splitlines()
    assert "no display" in line and "--connect" in line and "rerun --serve-web" in line


def test_live_without_a_display_is_refused_before_the_run_exists(cli, tmp_path):
    args = ["record", "dqn", "--map", "barto-small", "--episodes", "50", "--live"]
    p = cli(*args, "--root", tmp_path, "--name", "l", env=_no_display(), timeout=600)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    assert "no display" in p.stderr and not (tmp_path / "l").exists()


def test_watch_and_live_to_a_port_where_no_viewer_listens_end_in_one_line(recorded, cli, tmp_path):
    import socket

    with socket.create_server(("127.0.0.1", 0)) as s:
        port = s.getsockname()[1]  # closed when the block ends: nothing listens there
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    root, rec, _ = recorded
    for args in (["watch", rec.run_id, "--root", root],
                 ["record", "dqn", "--map", "barto-small", "--episodes", "50", "--root",
                  tmp_path, "--name", "l"]):  # fmt: skip
        flag = "--connect" if args[0] == "watch" else "--live"
        p = cli(*args, flag, url, home=tmp_path, timeout=600)
        assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
        (line,) = p.stderr.strip().splitlines()
        assert f"cannot reach a rerun viewer at {url}: Connection refused" in line
    assert not (tmp_path / "l").exists()
