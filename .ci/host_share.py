#!/usr/bin/env python3
"""Prints how the machine's CPU time went between two `/proc/stat` `cpu` lines (argv 1, 2):
steal, busy and idle as shares of all cores, so a CI log says how contended its run was."""
import sys

a, b = ([int(x) for x in line.split()[1:9]] for line in sys.argv[1:3])
d = [y - x for x, y in zip(a, b)]
total = max(sum(d), 1)
user, nice, system, idle, iowait, irq, softirq, steal = d
busy = user + nice + system + irq + softirq
print(
    f"-- machine over the test step: steal {100 * steal / total:.1f} %, "
    f"busy {100 * busy / total:.1f} %, idle {100 * (idle + iowait) / total:.1f} % "
    f"(all cores, {total} clock ticks)"
)
