"""Process-level pipeline: player, node loops, and the orchestration of a run."""
