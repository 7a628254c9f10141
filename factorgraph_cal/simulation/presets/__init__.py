"""Named simulation presets (TOML), read by factorgraph_cal.simulation.simulate."""
