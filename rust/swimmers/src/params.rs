//! The physical parameters of a chain of three-sphere swimmers, in one validated struct.

use crate::error::SwimmerError;

/// Largest `arm_extended / radius` for a tabulated pair.
pub const MAX_TABULATED_ARM_PER_RADIUS: f64 = 100.0;
/// Largest `arm_extended / radius` for integrated steps.
pub const MAX_ARM_PER_RADIUS: f64 = 1000.0;
/// Smallest and largest sphere radius. The step is computed in units of the radius (and the
/// viscosity drops out of the kinematics), so any length scale in between costs the same and
/// gives the same motion scaled; the bounds keep the positions of any episode finite and its
/// displacements normal floating-point numbers.
pub const RADIUS_RANGE: (f64, f64) = (1e-280, 1e280);
/// Most swimmers in one chain. A step costs O(N^2) with collocation and O(N^3) when RK4 decides
/// a step near contact (about a second at 64): longer chains are refused, not left to hang.
pub const MAX_SWIMMERS: usize = 64;
/// Most RK4 substeps per step: at 4096 the RK4 error of a step (~1e-14 radii) is round-off,
/// and more only multiply the cost (a step table of 65536 substeps takes minutes to build).
pub const MAX_SUBSTEPS: usize = 4096;

/// Which pair mobility couples two distinct spheres.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mobility {
    /// Oseen tensor `(I + r r / |r|^2) / (8 pi mu |r|)`: leading order in `R / |r|`, the paper's model.
    Oseen,
    /// Rotne-Prager-Yamakawa tensor for equal spheres that do not overlap:
    /// `[(1 + 2R^2/(3r^2)) I + (1 - 2R^2/r^2) r r / r^2] / (8 pi mu r)`.
    RotnePragerYamakawa,
}

impl Mobility {
    /// Parses the names used on the Python side (`"oseen"`, `"rpy"`).
    pub fn from_name(name: &str) -> Result<Self, SwimmerError> {
        match name {
            "oseen" => Ok(Self::Oseen),
            "rpy" => Ok(Self::RotnePragerYamakawa),
            other => Err(SwimmerError::UnknownMobility(other.to_string())),
        }
    }

    /// The name accepted by [`Mobility::from_name`].
    pub fn name(self) -> &'static str {
        match self {
            Self::Oseen => "oseen",
            Self::RotnePragerYamakawa => "rpy",
        }
    }
}

/// How a step that is not looked up in the step table is integrated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Integrator {
    /// Classical RK4 with [`SwimmerParams::substeps`] substeps per step.
    Rk4,
    /// Six-point Gauss-Legendre collocation (order 12) over 1 to 4 substeps chosen from the
    /// smallest gap, started from each swimmer's lone motion; steps that come within about
    /// 0.6 strokes of contact (and uncalibrated geometries) fall back to RK4. The default:
    /// 50 - 100x fewer velocity evaluations than RK4 x 256 at the same accuracy.
    Collocation,
}

impl Integrator {
    /// Parses the names used on the Python side (`"rk4"`, `"collocation"`).
    pub fn from_name(name: &str) -> Result<Self, SwimmerError> {
        match name {
            "rk4" => Ok(Self::Rk4),
            "collocation" => Ok(Self::Collocation),
            other => Err(SwimmerError::UnknownIntegrator(other.to_string())),
        }
    }

    /// The name accepted by [`Integrator::from_name`].
    pub fn name(self) -> &'static str {
        match self {
            Self::Rk4 => "rk4",
            Self::Collocation => "collocation",
        }
    }
}

/// Everything that fixes the mechanics of one swimmer chain.
///
/// Lengths are in units of the sphere radius when `radius = 1` (the paper's scaling), the
/// viscosity is 1, and one learning step is one unit of time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SwimmerParams {
    /// Sphere radius `R` (length). Default 1.
    pub radius: f64,
    /// Centre-to-centre length of an extended arm (length). Default 10.
    pub arm_extended: f64,
    /// Centre-to-centre length of a contracted arm (length). Default 6. Must be `< arm_extended`
    /// and `>= 2 radius` so that the spheres of one swimmer never overlap.
    pub arm_contracted: f64,
    /// Dynamic viscosity `mu`. Default 1.
    pub viscosity: f64,
    /// Pair mobility between distinct spheres. Default [`Mobility::Oseen`].
    pub mobility: Mobility,
    /// How steps are integrated. Default [`Integrator::Collocation`].
    pub integrator: Integrator,
    /// Number of classical fourth-order Runge-Kutta substeps per learning step (the RK4
    /// integrator, and collocation's fallback near contact): the accuracy knob of RK4. The error of the per-step displacement falls as `substeps^-4`;
    /// the default 256 keeps it below 1e-9 for the default geometry, even for steps that end
    /// with spheres nearly touching (`cargo run --release --example accuracy`).
    pub substeps: usize,
    /// For a pair (N = 2), step through the tabulated step map ([`crate::StepTable`]) built
    /// once per parameter set from this integrator, instead of integrating every step.
    /// Default `true`; other N always integrate.
    pub tabulate: bool,
}

impl Default for SwimmerParams {
    fn default() -> Self {
        Self {
            radius: 1.0,
            arm_extended: 10.0,
            arm_contracted: 6.0,
            viscosity: 1.0,
            mobility: Mobility::Oseen,
            integrator: Integrator::Collocation,
            substeps: 256,
            tabulate: true,
        }
    }
}

impl SwimmerParams {
    /// Checks every field; the error names the offending value.
    pub fn validate(&self) -> Result<(), SwimmerError> {
        for (name, value) in [
            ("radius", self.radius),
            ("arm_extended", self.arm_extended),
            ("arm_contracted", self.arm_contracted),
            ("viscosity", self.viscosity),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(SwimmerError::NonPositive { name, value });
            }
        }
        let (lo, hi) = RADIUS_RANGE;
        if !(lo..=hi).contains(&self.radius) {
            return Err(SwimmerError::OutOfRange { name: "radius", value: self.radius, low: lo, high: hi });
        }
        if self.arm_contracted >= self.arm_extended {
            return Err(SwimmerError::ContractedNotShorter { contracted: self.arm_contracted, extended: self.arm_extended });
        }
        if self.arm_contracted < 2.0 * self.radius {
            return Err(SwimmerError::Overlap { what: "arm_contracted", distance: self.arm_contracted, min: 2.0 * self.radius });
        }
        // Lengths span a sane range of radii: the step table's pieces scale as 1 / radius (its
        // build time and memory with them), and past 1e3 radii the point-force model of
        // spheres this small gains nothing.
        let max_ratio = if self.tabulate { MAX_TABULATED_ARM_PER_RADIUS } else { MAX_ARM_PER_RADIUS };
        if !(self.arm_extended <= max_ratio * self.radius) {
            return Err(SwimmerError::ArmPerRadius {
                arm: self.arm_extended,
                radius: self.radius,
                ratio: self.arm_extended / self.radius,
                max: max_ratio,
                hint: if self.tabulate { " for a tabulated pair (tabulate=False allows 1000)" } else { "" },
            });
        }
        if self.substeps == 0 || self.substeps > MAX_SUBSTEPS {
            return Err(SwimmerError::CountOutOfRange {
                name: "substeps",
                value: self.substeps as u64,
                low: 1,
                high: MAX_SUBSTEPS as u64,
                hint: " (at 4096 the RK4 error of a step is round-off)",
            });
        }
        Ok(())
    }

    /// The same swimmers in units of their sphere radius and viscosity (`radius = 1`,
    /// `viscosity = 1`). Stokes flow is linear and the arms are prescribed, so the motion over
    /// a step is the same in these units, scaled by the radius: every step is computed here.
    pub fn in_radius_units(&self) -> SwimmerParams {
        SwimmerParams {
            radius: 1.0,
            arm_extended: self.arm_extended / self.radius,
            arm_contracted: self.arm_contracted / self.radius,
            viscosity: 1.0,
            ..*self
        }
    }

    /// Arm length for an arm state (`true` = extended).
    #[inline]
    pub fn arm_length(&self, extended: bool) -> f64 {
        if extended {
            self.arm_extended
        } else {
            self.arm_contracted
        }
    }

    /// Self mobility `1 / (6 pi mu R)`.
    #[inline]
    pub fn self_mobility(&self) -> f64 {
        1.0 / (6.0 * std::f64::consts::PI * self.viscosity * self.radius)
    }

    /// Axial pair mobility of two distinct spheres a distance `r > 0` apart on the common axis:
    /// the `xx` entry of the pair tensor for a separation along `x`.
    #[inline]
    pub fn axial_mobility(&self, r: f64) -> f64 {
        self.axial_mobilities([r])[0]
    }

    /// [`SwimmerParams::axial_mobility`] of `K` distances at once (the divisions vectorize).
    #[inline]
    pub fn axial_mobilities<const K: usize>(&self, r: [f64; K]) -> [f64; K] {
        let c = 1.0 / (4.0 * std::f64::consts::PI * self.viscosity);
        // One division per distance: divisions are what the hot loops of collocation wait on.
        let inv = r.map(|r| 1.0 / r);
        if self.mobility == Mobility::RotnePragerYamakawa {
            let a2 = 2.0 * self.radius * self.radius / 3.0;
            inv.map(|i| c * i * (1.0 - a2 * i * i))
        } else {
            inv.map(|i| c * i)
        }
    }
}
