"""Section IV of the paper as small numpy functions: frame, snapshots, nodes, edge rules,
padding. ``build.build_graph`` assembles them into the schema's arrays."""
