//! The grasped object: a massless elastic body (eq. 13).
//!
//! Modelling choices the paper leaves open (see `docs/reproduction.md`):
//! - Being massless and free, the object cannot resist one finger alone: a
//!   single touching finger slides it (its centre follows that finger).
//!   Force arises only when the finger gap is below the rest width W.
//! - While squeezed the deformation is shared equally, so each fingertip
//!   sinks ΔW/2 and the centre is the fingers' midpoint.

use super::config::ObjectConfig;

/// Object state: stiffness, rest width and current centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Object {
    /// K [N/m].
    pub stiffness: f64,
    /// W [m].
    pub width: f64,
    /// Current centre [m] (x_m before contact).
    pub center: f64,
}

impl Object {
    /// The object at rest at x_m.
    pub fn new(c: &ObjectConfig) -> Self {
        Self {
            stiffness: c.stiffness,
            width: c.width,
            center: c.center,
        }
    }

    /// ΔW = W − (x₁ − x₂) where positive, else 0: the sinkage (eq. 13).
    #[inline]
    pub fn sinkage(&self, x: [f64; 2]) -> f64 {
        (self.width - (x[0] - x[1])).max(0.0)
    }

    /// Contact forces on the fingers, f_c1 = KΔW, f_c2 = −KΔW (eq. 13).
    #[inline]
    pub fn contact_forces(&self, x: [f64; 2]) -> [f64; 2] {
        let f = self.stiffness * self.sinkage(x);
        [f, -f]
    }

    /// Moves the centre as the massless-object constraint demands.
    pub fn update_center(&mut self, x: [f64; 2]) {
        let half = 0.5 * self.width;
        if self.sinkage(x) > 0.0 {
            self.center = 0.5 * (x[0] + x[1]);
        } else if x[0] < self.center + half {
            self.center = x[0] - half; // finger 1 pushes it towards −x
        } else if x[1] > self.center - half {
            self.center = x[1] + half; // finger 2 pushes it towards +x
        }
    }

    /// Signed distance from each fingertip to the object surface [m];
    /// negative while the fingertip sinks in (−ΔW/2 each).
    pub fn distances(&self, x: [f64; 2]) -> [f64; 2] {
        let dw = self.sinkage(x);
        if dw > 0.0 {
            [-0.5 * dw, -0.5 * dw]
        } else {
            let half = 0.5 * self.width;
            [x[0] - (self.center + half), (self.center - half) - x[1]]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obj() -> Object {
        Object {
            stiffness: 100.0,
            width: 0.06,
            center: 0.03,
        }
    }

    #[test]
    fn force_only_while_squeezed() {
        let o = obj();
        assert_eq!(o.contact_forces([0.11, -0.11]), [0.0, 0.0]);
        let f = o.contact_forces([0.05, 0.0]);
        assert!((f[0] - 1.0).abs() < 1e-12 && (f[1] + 1.0).abs() < 1e-12);
    }

    #[test]
    fn distances_before_and_during_contact() {
        let mut o = obj();
        let l = o.distances([0.11, -0.11]);
        assert!((l[0] - 0.05).abs() < 1e-12 && (l[1] - 0.11).abs() < 1e-12);
        // Finger 1 alone pushes the object towards −x.
        o.update_center([0.05, -0.11]);
        assert!((o.center - 0.02).abs() < 1e-12);
        assert_eq!(o.distances([0.05, -0.11])[0], 0.0);
        // Squeezed: equal sinkage.
        o.update_center([0.04, -0.0]);
        let l = o.distances([0.04, 0.0]);
        assert!((l[0] + 0.01).abs() < 1e-12 && (l[1] + 0.01).abs() < 1e-12);
    }
}
