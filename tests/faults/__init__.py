"""Fault-injection suite (docs/design.md §11): damaged input, kills, full disks, filter faults."""
