"""racelog for outside learners: any training loop recorded (``record``), Stable-Baselines3
on board (``sb3``)."""
