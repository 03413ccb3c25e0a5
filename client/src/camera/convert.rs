//! Pixel-format conversion of camera frames to packed RGB8.
