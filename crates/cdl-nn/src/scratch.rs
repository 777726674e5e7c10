//! Fallible allocation of the passes' buffers. Their sizes come from the caller (the batch,
//! the variants, the network's widths), so a buffer that cannot be allocated is an
//! [`NnError::Memory`] naming it, never an abort of the process.

use crate::error::NnError;

/// The error for `what`, `elements` elements of `T`.
fn memory<T>(what: &'static str, elements: u128) -> NnError {
    NnError::Memory {
        what,
        elements,
        element_bytes: std::mem::size_of::<T>().max(1),
    }
}

/// The product of `factors` as a length of `T`s that can be allocated (its bytes at most
/// `isize::MAX`), or the error naming `what`.
fn length<T>(what: &'static str, factors: &[usize]) -> Result<usize, NnError> {
    let elements: u128 = factors.iter().map(|&f| f as u128).product();
    let bytes = elements.checked_mul(std::mem::size_of::<T>().max(1) as u128);
    match (usize::try_from(elements), bytes) {
        (Ok(len), Some(bytes)) if bytes <= isize::MAX as u128 => Ok(len),
        _ => Err(memory::<T>(what, elements)),
    }
}

/// An empty vector with room for `len` elements (exactly), or the error naming `what`.
fn with_room<T>(what: &'static str, len: usize) -> Result<Vec<T>, NnError> {
    let mut v = Vec::new();
    v.try_reserve_exact(len)
        .map_err(|_| memory::<T>(what, len as u128))?;
    Ok(v)
}

/// An empty vector with room for the product of `factors` elements, or the error naming
/// `what`.
pub(crate) fn reserved<T>(what: &'static str, factors: &[usize]) -> Result<Vec<T>, NnError> {
    with_room(what, length::<T>(what, factors)?)
}

/// A vector of the product of `factors` copies of `value`, or the error naming `what`.
pub(crate) fn filled<T: Clone>(
    what: &'static str,
    factors: &[usize],
    value: T,
) -> Result<Vec<T>, NnError> {
    let len = length::<T>(what, factors)?;
    let mut v = with_room(what, len)?;
    v.resize(len, value);
    Ok(v)
}

/// A copy of `values`, or the error naming `what`.
pub(crate) fn copied<T: Clone>(what: &'static str, values: &[T]) -> Result<Vec<T>, NnError> {
    let mut v = with_room(what, values.len())?;
    v.extend_from_slice(values);
    Ok(v)
}

/// Room in `v` for `additional` more elements (growing as `push` does, so that repeated calls
/// stay amortised), or the error naming `what`.
pub(crate) fn grow<T>(
    v: &mut Vec<T>,
    what: &'static str,
    additional: usize,
) -> Result<(), NnError> {
    v.try_reserve(additional)
        .map_err(|_| memory::<T>(what, v.len() as u128 + additional as u128))
}

/// `v` resized to the product of `factors` elements, new ones `value`, or the error naming
/// `what` (`v` unchanged then).
pub(crate) fn resized<T: Clone>(
    v: &mut Vec<T>,
    what: &'static str,
    factors: &[usize],
    value: T,
) -> Result<(), NnError> {
    let len = length::<T>(what, factors)?;
    v.try_reserve_exact(len.saturating_sub(v.len()))
        .map_err(|_| memory::<T>(what, len as u128))?;
    v.resize(len, value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_beyond_memory_are_errors_naming_the_buffer() {
        // The element count overflows usize; its bytes overflow isize; no address space has it.
        let cases: [&[usize]; 3] = [&[usize::MAX, 3], &[usize::MAX / 2], &[1 << 30, 1 << 20]];
        for factors in cases {
            let err = filled("pooled features", factors, 0.0f32).unwrap_err();
            let elements: u128 = factors.iter().map(|&f| f as u128).product();
            assert_eq!(
                err,
                NnError::Memory {
                    what: "pooled features",
                    elements,
                    element_bytes: 4
                }
            );
            assert!(
                err.to_string()
                    .starts_with("not enough memory for the fused pass's pooled features: "),
                "{err}"
            );
        }
        let mut v = vec![1u8; 3];
        assert!(grow(&mut v, "z", usize::MAX).is_err());
        assert!(resized(&mut v, "z", &[usize::MAX, 2], 0).is_err());
        assert_eq!(v, [1, 1, 1], "a failed resize leaves the vector as it was");
    }

    #[test]
    fn buffers_have_the_asked_sizes_and_values() {
        assert_eq!(filled("x", &[3, 4], 7u8).unwrap(), vec![7; 12]);
        assert_eq!(
            filled("x", &[], 1i32).unwrap(),
            vec![1],
            "an empty product is 1"
        );
        assert!(filled("x", &[0, usize::MAX], 0.0f32).unwrap().is_empty());
        assert_eq!(copied("x", &[1.5f32, 2.5]).unwrap(), [1.5, 2.5]);
        let mut v = vec![1.0f32; 2];
        resized(&mut v, "x", &[2, 2], 0.0).unwrap();
        assert_eq!(v, [1.0, 1.0, 0.0, 0.0]);
        resized(&mut v, "x", &[1], 0.0).unwrap();
        assert_eq!(v, [1.0]);
        let mut e: Vec<u64> = Vec::new();
        grow(&mut e, "x", 5).unwrap();
        assert!(e.capacity() >= 5);
    }
}
