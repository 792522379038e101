"""The host: serial drivers, kinematics, sweep plans, run engine, datasets, CLI."""
