"""A CAN-bus arm: the frame codec, the arm (a plant), and an emulated robot behind the same codec."""
