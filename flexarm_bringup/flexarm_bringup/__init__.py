"""flexarm_bringup: the paper's cases, the ``flexarm`` CLI, launch files and experiment tooling."""
