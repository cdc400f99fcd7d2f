"""The Racetrack model: maps, the transition model, settings, features, the A* expert
and the exact oracle, gymnasium environments."""
