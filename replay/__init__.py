"""Data: INTERACTION track files, maps, reference paths, samples, generated scenarios, replay."""
