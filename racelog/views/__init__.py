"""What people look at: replays (rerun .rrd files) and the study report."""
