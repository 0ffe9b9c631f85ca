"""Sweeps: a recipe (fuse configuration + grid) expanded into cells, run locally or on a Dask cluster.

Kept light: nothing heavy is imported here. Use `toolkit.sweep.recipe.load_recipe`,
`toolkit.sweep.run.run_sweep` and `toolkit.sweep.report.write_report`.
"""
