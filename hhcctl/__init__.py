"""hhcctl: harmonic analysis, identification and constrained HHC for rotor test rigs.

The package is a library first; :mod:`hhcctl.cli` is a thin front over it.

Sub-packages
------------
hhcctl.formats
    Recording readers and writers (TEDAS-like ``.tdx``, MCAP archives).
hhcctl.pipelines
    Harmonic analysis, transfer-matrix identification, the controller.
hhcctl.hil
    The rotor/balance plant and the META rig emulator.
"""

__version__ = "0.1.0"
