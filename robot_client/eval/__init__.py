"""`robot_client eval`: a fixed evaluation suite over the remote policy path, reported as
results.json (schema "geact-eval/1", see report.py), results.md and results.png.

suites.py says which tasks (and OOD switches, stress scenarios) a suite holds, run.py runs them
through the same episode and stress functions `simulate` and `stress` use, stats.py holds the
Wilson interval, report.py writes the three files.
"""
