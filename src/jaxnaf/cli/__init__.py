"""The console commands: jaxnaf-train (train), jaxnaf-sweep (sweep), jaxnaf-eval (eval),
jaxnaf-bench (bench)."""
