//! motion-ctrl
