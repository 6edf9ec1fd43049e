"""Hardware-in-the-loop: the rotor/balance plant and the META rig emulator."""
