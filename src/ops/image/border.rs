//! Border modes of the CPU references, as OpenCV names them.

/// `BORDER_REFLECT_101`: `gfedcb|abcdefgh|gfedcba`.
pub(crate) fn reflect101(i: isize, n: usize) -> usize {
    if n == 1 {
        return 0;
    }
    let n = n as isize;
    let mut i = i;
    while i < 0 || i >= n {
        i = if i < 0 { -i } else { 2 * n - 2 - i };
    }
    i as usize
}

/// `BORDER_REPLICATE`: `aaaaaa|abcdefgh|hhhhhhh`.
pub(crate) fn clampi(i: isize, n: usize) -> usize {
    i.clamp(0, n as isize - 1) as usize
}
