"""Studies: seeded flights, their scoring and the reports built on them."""
