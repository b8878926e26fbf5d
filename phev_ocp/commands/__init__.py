"""Sub-commands of ``phev-ocp`` beyond the built-in ones, one module each.

A module registers a :class:`phev_ocp.registry.Command` in :data:`phev_ocp.registry.COMMANDS`;
``phev_ocp.cli.build_parser`` adds a parser for every registered command.  Keep the modules light
at import: the parser imports them all on every start.
"""
