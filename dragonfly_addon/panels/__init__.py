"""N-panel UI (View3D > Sidebar > Dragonfly): layout only, no logic."""
