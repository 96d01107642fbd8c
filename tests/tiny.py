"""The tiny jaxnaf-train configuration every subprocess run of the suite uses
(test_cli, test_checkpoint, test_reliability, test_eval): one configuration, one
compiled program, which the run's shared compile cache (conftest) holds after its first
compile. Run options (--episodes, --checkpoint-every, ...) do not change the program.
On `lqr`, the pure-JAX task: what these tests check is the command around the training
step, and its program compiles ~2.5x faster than on an MJX task."""

TINY = ["--env", "lqr", "--horizon", "20", "--hidden", "16,16",
        "--buffer-capacity", "1000", "--batch-size", "8", "--updates-per-step", "1",
        "--eval-every", "3", "--eval-episodes", "2", "--quiet"]
