"""Subcommands of the `jaxrail` CLI; see jaxrail.cli."""
