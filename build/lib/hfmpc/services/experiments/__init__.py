"""`hfmpc bench`: the paper's experiments (Structured 3-D, maze, flight) as resumable episode jobs, their tables in
results.json and report.md, and the paper-style figures (docs/reference.md; paper section IV).

- cli.py: the subcommand's parser and handler (light imports);  bench.py: runs the suites, writes the outputs;
- jobs.py: episode jobs, worker processes, resumable storage, field files;  progress.py: the stderr progress bar;
- structured.py, maze.py, flight.py: each suite's tables (flight.py also flies or reads the runs);
- stats.py: quartiles, percentiles, paired differences;  lists.py: `0,3,7` / `0-9` index lists;
- figures.py: matplotlib PNGs;  report.py: report.md.
"""
