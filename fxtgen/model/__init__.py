"""Plain data shared by every stage: the spec as parsed, the resolved chain, expression trees,
runs."""
