//! `flashvla check`: every kernel against its CPU twin at realistic shapes.
