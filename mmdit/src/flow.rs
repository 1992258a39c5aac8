//! Flow-matching inference: Euler integration of a velocity field from `tau = 0` (noise)
//! to `tau = 1` (the chunk).
//!
//! Training pairs a chunk `A` with noise `eps` on the straight path
//! `A^tau = tau A + (1 - tau) eps` whose velocity is `A - eps`; inference integrates the
//! learned field `v(x, tau)` with `K` steps of `1 / K`: `x_{k+1} = x_k + v(x_k, k / K) / K`.

/// Integrates `velocity(x, k, tau)` (step `k`, `tau = k / steps`) from `x0` with `steps`
/// Euler steps; returns `x` at `tau = 1`. `velocity` returns the velocity for every
/// value of `x`.
pub fn euler<E>(
    x0: Vec<f32>,
    steps: usize,
    mut velocity: impl FnMut(&[f32], usize, f64) -> Result<Vec<f32>, E>,
) -> Result<Vec<f32>, E> {
    let mut x = x0;
    let dt = 1.0 / steps.max(1) as f64;
    for k in 0..steps.max(1) {
        let tau = k as f64 * dt;
        let v = velocity(&x, k, tau)?;
        for (xi, vi) in x.iter_mut().zip(&v) {
            *xi += (dt as f32) * vi;
        }
    }
    Ok(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::convert::Infallible;

    /// The flow-matching target field of a single chunk `a`: along the straight path
    /// from any `x0` the velocity is constant, `a - x0`, and Euler is exact at any K.
    #[test]
    fn a_straight_flow_reaches_its_chunk_exactly_at_any_step_count() {
        let x0 = vec![0.3f32, -1.2, 2.0];
        let a = [1.0f32, 0.5, -0.25];
        let v: Vec<f32> = a.iter().zip(&x0).map(|(a, x)| a - x).collect();
        for k in [1, 3, 10] {
            let x1 = euler(x0.clone(), k, |_, _, _| Ok::<_, Infallible>(v.clone())).unwrap();
            for (got, want) in x1.iter().zip(&a) {
                assert!((got - want).abs() < 1e-6, "K={k}: {x1:?}");
            }
        }
    }

    /// The marginal field of the path from noise to a point mass at `a`:
    /// `v(x, tau) = (a - x) / (1 - tau)`, whose closed-form flow from any `x0` is
    /// `x(tau) = tau a + (1 - tau) x0`. Euler with `1/K` steps lands on `a` exactly,
    /// since the last step (from `tau = 1 - 1/K`) has `dt / (1 - tau) = 1`; and every
    /// intermediate value is on the straight line.
    #[test]
    fn the_point_mass_flow_follows_its_closed_form() {
        let x0 = vec![-2.0f32, 0.7];
        let a = [0.5f32, 1.5];
        let mut seen = Vec::new();
        let x1 = euler(x0.clone(), 8, |x, _, tau| {
            for (i, xi) in x.iter().enumerate() {
                let closed = tau as f32 * a[i] + (1.0 - tau as f32) * x0[i];
                seen.push((xi - closed).abs());
            }
            Ok::<_, Infallible>(x.iter().zip(&a).map(|(x, a)| (a - x) / (1.0 - tau as f32)).collect())
        })
        .unwrap();
        assert!(seen.iter().all(|e| *e < 1e-5), "{seen:?}");
        for (got, want) in x1.iter().zip(&a) {
            assert!((got - want).abs() < 1e-5, "{x1:?}");
        }
    }

    /// A curved field, `v = lambda x`, has the closed-form flow `x0 e^lambda`; Euler's
    /// answer is `x0 (1 + lambda / K)^K` (a first-order method), so its error against the
    /// closed form shrinks about as `1 / K`.
    #[test]
    fn a_linear_field_converges_to_its_exponential_flow_at_first_order() {
        let lambda = 0.8f64;
        let x0 = 1.5f64;
        let exact = x0 * lambda.exp();
        let mut errors = Vec::new();
        for k in [4usize, 8, 16, 32] {
            let x1 = euler(vec![x0 as f32], k, |x, _, _| Ok::<_, Infallible>(vec![lambda as f32 * x[0]])).unwrap()[0];
            let euler_closed = x0 * (1.0 + lambda / k as f64).powi(k as i32);
            assert!((f64::from(x1) - euler_closed).abs() < 1e-5, "K={k}: {x1} vs {euler_closed}");
            errors.push((exact - f64::from(x1)).abs());
        }
        for w in errors.windows(2) {
            let ratio = w[0] / w[1];
            assert!((1.8..2.2).contains(&ratio), "error ratio {ratio} when K doubles: {errors:?}");
        }
    }
}
