"""Package data: the contest2019 catalog and maps, camera presets, recommended catalog depths."""
