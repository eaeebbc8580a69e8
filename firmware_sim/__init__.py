"""A Teledyne RDI Navigator stand-in: Snapir recordings replayed as PD0, with faults on demand.

``synth`` turns a trajectory into ensembles, ``faults`` injects dropouts and
byte corruption (both pure and seeded), ``outputs`` writes the stream to a
pty, TCP clients or a file, and ``cli`` paces it. PD0 encoding is dvlbridge's
own codec, so simulator and bridge share one implementation.
"""
