"""rbve.commands: the `rbve` command modules that compose several layers (each: add_arguments, run)."""
