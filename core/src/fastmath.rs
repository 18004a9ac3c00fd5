//! Exact `floor`, `ceil` and `round` for the renderer's inner loops, without a libm call: the x86-64
//! baseline has no SSE4.1 rounding instruction, so `f64::floor` there is a function call, and the
//! renderer makes millions per view. Same results as the standard functions (tested), only faster.

/// Beyond this magnitude every f64 is an integer.
const INTEGRAL_F64: f64 = 4_503_599_627_370_496.0; // 2^52
/// Beyond this magnitude every f32 is an integer.
const INTEGRAL_F32: f32 = 8_388_608.0; // 2^23

/// `x.floor()`, except that -0.0 may come back as 0.0.
#[inline]
pub fn floor(x: f64) -> f64 {
    if x.abs() < INTEGRAL_F64 {
        let t = x as i64 as f64;
        if t > x {
            t - 1.0
        } else {
            t
        }
    } else {
        x.floor()
    }
}

/// `x.ceil()`, except that values in (-1, 0] may come back as 0.0 instead of -0.0.
#[inline]
pub fn ceil(x: f64) -> f64 {
    if x.abs() < INTEGRAL_F64 {
        let t = x as i64 as f64;
        if t < x {
            t + 1.0
        } else {
            t
        }
    } else {
        x.ceil()
    }
}

/// `x.round()` (half away from zero) for f32, except that -0.0 may come back as 0.0.
#[inline]
pub fn round_f32(x: f32) -> f32 {
    if x.abs() < INTEGRAL_F32 {
        let t = x as i32 as f32;
        // The fractional part of an f32 below 2^23 is exact.
        let f = x - t;
        if f >= 0.5 {
            t + 1.0
        } else if f <= -0.5 {
            t - 1.0
        } else {
            t
        }
    } else {
        x.round()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn same(a: f64, b: f64) -> bool {
        a == b || (a.is_nan() && b.is_nan())
    }

    #[test]
    fn agree_with_the_standard_functions() {
        let mut vals = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.5,
            -1.5,
            2.5,
            0.49999999999999994,
            -0.49999999999999994,
            1e-300,
            -1e-300,
            4_503_599_627_370_495.5,
            -4_503_599_627_370_495.5,
            9e15,
            -9e15,
            1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
        ];
        // splitmix64 over wide and narrow ranges.
        let mut z: u64 = 0x1234_5678;
        for i in 0..200_000 {
            z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut y = z;
            y = (y ^ (y >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            y = (y ^ (y >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            y ^= y >> 31;
            let u = (y >> 11) as f64 / (1u64 << 53) as f64;
            let scale = [1.0, 4.0, 1000.0, 1e7, 1e16][i % 5];
            vals.push((u - 0.5) * 2.0 * scale);
            // Exact halves and near-halves.
            vals.push(((u * 2000.0).floor() - 1000.0) / 2.0);
        }
        for &x in &vals {
            assert!(
                same(floor(x), x.floor()),
                "floor({x:e}) = {} vs {}",
                floor(x),
                x.floor()
            );
            assert!(
                same(ceil(x), x.ceil()),
                "ceil({x:e}) = {} vs {}",
                ceil(x),
                x.ceil()
            );
            let xf = x as f32;
            let (a, b) = (round_f32(xf), xf.round());
            assert!(
                a == b || (a.is_nan() && b.is_nan()),
                "round({xf:e}) = {a} vs {b}"
            );
            let xn = f32::from_bits(xf.to_bits().wrapping_sub(1));
            let (a, b) = (round_f32(xn), xn.round());
            assert!(
                a == b || (a.is_nan() && b.is_nan()),
                "round({xn:e}) = {a} vs {b}"
            );
        }
    }
}
