"""One module per study; ``experiments.run_all`` is the main job."""
