"""``aoc bench``: one benchmark per module, each a function returning a JSON-serialisable dict
with the CPU model (``sim``, ``dataset``, ``train``, ``closed_loop``, ``infer``, ``linear``,
``experiment``). A wing beside the CLI: nothing in the library imports it."""
