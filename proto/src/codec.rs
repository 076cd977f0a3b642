//! Tensor codec: dense little-endian bytes plus dtype and shape.
//!
//! Every tensor on the wire goes through [`f32_tensor`] / [`u8_tensor`] on the way out and
//! [`decode_f32`] / [`decode_u8`] on the way in, so shape and size checks live in one place.
use crate::pb::{DType, Tensor};

/// Why a wire tensor could not be decoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    /// The tensor field was absent.
    #[error("missing tensor")]
    Missing,
    /// The dtype was not the one expected.
    #[error("dtype {got:?}, expected {want:?}")]
    DType {
        /// Found.
        got: DType,
        /// Expected.
        want: DType,
    },
    /// The shape was not the one expected.
    #[error("shape {got:?}, expected {want:?}")]
    Shape {
        /// Found.
        got: Vec<u64>,
        /// Expected.
        want: Vec<u64>,
    },
    /// The byte length does not match dtype x product(shape).
    #[error("{got} bytes for shape {shape:?}, expected {want}")]
    Size {
        /// Found.
        got: usize,
        /// Expected.
        want: usize,
        /// The shape.
        shape: Vec<u64>,
    },
}

/// Encodes `data` (row-major, `shape`) as an f32 wire tensor.
pub fn f32_tensor(data: &[f32], shape: &[usize]) -> Tensor {
    debug_assert_eq!(data.len(), shape.iter().product::<usize>());
    Tensor {
        dtype: DType::DtypeF32 as i32,
        shape: shape.iter().map(|&d| d as u64).collect(),
        data: bytemuck::cast_slice(data).to_vec().into(),
    }
}

/// Encodes `data` (row-major, `shape`) as an i32 wire tensor.
pub fn i32_tensor(data: &[i32], shape: &[usize]) -> Tensor {
    debug_assert_eq!(data.len(), shape.iter().product::<usize>());
    Tensor {
        dtype: DType::DtypeI32 as i32,
        shape: shape.iter().map(|&d| d as u64).collect(),
        data: data.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>().into(),
    }
}

/// Encodes `data` (row-major, `shape`) as a u8 wire tensor.
pub fn u8_tensor(data: &[u8], shape: &[usize]) -> Tensor {
    debug_assert_eq!(data.len(), shape.iter().product::<usize>());
    Tensor {
        dtype: DType::DtypeU8 as i32,
        shape: shape.iter().map(|&d| d as u64).collect(),
        data: data.to_vec().into(),
    }
}

fn check<'a>(
    t: Option<&'a Tensor>,
    dtype: DType,
    shape: &[usize],
) -> Result<&'a Tensor, CodecError> {
    let t = t.ok_or(CodecError::Missing)?;
    let got = DType::try_from(t.dtype).unwrap_or(DType::DtypeUnspecified);
    if got != dtype {
        return Err(CodecError::DType { got, want: dtype });
    }
    let want: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
    if t.shape != want {
        return Err(CodecError::Shape { got: t.shape.clone(), want });
    }
    let elem = match dtype {
        DType::DtypeU8 => 1,
        _ => 4,
    };
    let want_bytes = shape.iter().product::<usize>() * elem;
    if t.data.len() != want_bytes {
        return Err(CodecError::Size {
            got: t.data.len(),
            want: want_bytes,
            shape: t.shape.clone(),
        });
    }
    Ok(t)
}

/// Decodes an f32 tensor of exactly `shape`.
pub fn decode_f32(t: Option<&Tensor>, shape: &[usize]) -> Result<Vec<f32>, CodecError> {
    let t = check(t, DType::DtypeF32, shape)?;
    // The bytes may not be 4-aligned, so copy through chunks.
    Ok(t.data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

/// Decodes an i32 tensor of exactly `shape`.
pub fn decode_i32(t: Option<&Tensor>, shape: &[usize]) -> Result<Vec<i32>, CodecError> {
    let t = check(t, DType::DtypeI32, shape)?;
    Ok(t.data.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

/// Decodes an f32 tensor of rank `rank` whose leading dimensions are `lead` (`None` leaves a
/// dimension free), returning the data and the full shape.
pub fn decode_f32_any(
    t: Option<&Tensor>,
    rank: usize,
    lead: &[Option<usize>],
) -> Result<(Vec<f32>, Vec<usize>), CodecError> {
    let shape = shape_of(t);
    let fits = shape.len() == rank
        && lead.iter().zip(&shape).all(|(want, got)| want.is_none_or(|w| w == *got));
    if t.is_some() && !fits {
        let want = (0..rank).map(|i| lead.get(i).copied().flatten().unwrap_or(0) as u64).collect();
        return Err(CodecError::Shape { got: shape.iter().map(|&d| d as u64).collect(), want });
    }
    Ok((decode_f32(t, &shape)?, shape))
}

/// Decodes a u8 tensor of exactly `shape`.
pub fn decode_u8(t: Option<&Tensor>, shape: &[usize]) -> Result<Vec<u8>, CodecError> {
    Ok(check(t, DType::DtypeU8, shape)?.data.to_vec())
}

/// The shape of a tensor as `usize`s (empty when absent).
pub fn shape_of(t: Option<&Tensor>) -> Vec<usize> {
    t.map(|t| t.shape.iter().map(|&d| d as usize).collect()).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_errors() {
        let t = f32_tensor(&[1.0, -2.5, 3.0, 4.0, 5.0, 6.0], &[2, 3]);
        assert_eq!(decode_f32(Some(&t), &[2, 3]).unwrap(), vec![1.0, -2.5, 3.0, 4.0, 5.0, 6.0]);
        assert!(matches!(decode_f32(Some(&t), &[3, 2]), Err(CodecError::Shape { .. })));
        assert!(matches!(decode_u8(Some(&t), &[2, 3]), Err(CodecError::DType { .. })));
        let mut short = t.clone();
        short.data = short.data.slice(..short.data.len() - 1);
        assert!(matches!(decode_f32(Some(&short), &[2, 3]), Err(CodecError::Size { .. })));
        assert_eq!(decode_f32(None, &[1]), Err(CodecError::Missing));
        let u = u8_tensor(&[0, 1, 1], &[3]);
        assert_eq!(decode_u8(Some(&u), &[3]).unwrap(), vec![0, 1, 1]);
        let i = i32_tensor(&[-1, 7], &[2]);
        assert_eq!(decode_i32(Some(&i), &[2]).unwrap(), vec![-1, 7]);
        let (v, shape) = decode_f32_any(Some(&t), 2, &[Some(2)]).unwrap();
        assert_eq!((v.len(), shape), (6, vec![2, 3]));
        assert!(matches!(decode_f32_any(Some(&t), 3, &[]), Err(CodecError::Shape { .. })));
    }
}
