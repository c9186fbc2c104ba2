"""What the project writes and what every file records: where files go (``paths``), output
paths checked before the work (``outputs``), content digests checked on load (``checksum``),
the code (``provenance``) and the machine (``machine``) a result comes from.

The bottom layer: it imports nothing else of the package, and everything may import it.
"""
