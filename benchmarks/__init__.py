"""The benchmarks of CR against π0.5: the Meta-World grids, their renderer and the cost scripts.

Run each script from the repository root as a module, `python -m benchmarks.<name>`
(benchmarks/README.md names the commands). `grid` is the grid machinery every grid, renderer and
cost script uses; `metaworld` the Meta-World setting the grids share with the main job
(examples/metaworld_main.py); the committed rows are under benchmarks/results/.
"""
