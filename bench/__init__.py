"""Benchmarks and evaluations that drive the product from outside, through its REST API and CLI.

No production module (backend, worker, robot_bridge, crowdgrasp) imports this package.
"""
