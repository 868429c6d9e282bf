"""The software-in-the-loop harness: the closed loop over CAN frames (SIL), fault injection, the CAN-only
HIL plant process and the recorded state streams.
"""
