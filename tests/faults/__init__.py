"""Fault-injection suite (DESIGN 11): damaged input, kills, full disks, filter faults."""
