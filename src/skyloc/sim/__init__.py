"""The simulator: a camera flown over an orthophoto (render, simulate) and the synthetic demo world."""
