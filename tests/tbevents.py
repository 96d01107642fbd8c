"""Reading TensorBoard event files back, for the tests that check them against the CSVs."""

from __future__ import annotations

import os
import struct


def scalars(log_dir) -> dict:
  """{(tag, step): value} of every scalar in the TFRecord event files directly in log_dir
  (later files win, as TensorBoard shows them)."""
  from tensorboardX.proto import event_pb2

  out = {}
  for name in sorted(os.listdir(log_dir)):
    path = os.path.join(log_dir, name)
    if not os.path.isfile(path):
      continue
    with open(path, "rb") as f:
      data = f.read()
    i = 0
    while i < len(data):  # records: u64 length, u32 crc, payload, u32 crc
      (n,) = struct.unpack("<Q", data[i:i + 8])
      event = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
      i += 12 + n + 4
      for v in event.summary.value:
        out[(v.tag, event.step)] = v.simple_value
  return out
