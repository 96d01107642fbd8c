"""Host-side infrastructure: CPU threading, run directories, logs, reports, the compile
cache, rendering and videos, machine identification."""
