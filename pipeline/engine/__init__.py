"""The engine: stages files loaded into a checked graph (graph, params), the content-addressed
cache (cache, hashing, lock), what is stale and why (plan, codehash), running stages locally or
on Ray behind one executor interface (runner, executors, ray_executor), what a stage receives
and declares (context, artifacts), progress and the Rerun recording (progress, viz) and the
command line (cli). Every module of this package is engine code: none counts in a stage's key.
"""
