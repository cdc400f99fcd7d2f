"""The learners: DQN (and its training rewards), imitation (LR, LDA, the MLP, DAgger) and
the expert data sets."""
