"""One-command recipes that chain recording, every training phase, export and evaluation.

This package sits above everything else (it drives robot_client, geact_server and services, each
as a child process or through its public API); nothing below imports it.
"""
