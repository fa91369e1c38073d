"""Models that map (history, scene, reference path) to a future."""
