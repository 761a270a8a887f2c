//! The simulated 3-axis stick-slip stage (X, Y in the control plane, Z carrying the probe): three
//! independent [`AxisSimulator`]s behind the [`Stage`] trait, built from a validated platform
//! file or from the embedded default platform.

use super::axis_sim::{AxisSimulator, Integrator};
use super::params::PlatformParams;
use super::{Drive, PlantError, Stage};
use crate::axis::Axis;
use std::path::Path;

/// Physics-based simulated stage (the default platform).
#[derive(Debug, Clone)]
pub struct PhysicsStage {
    params: PlatformParams,
    axes: [AxisSimulator; 3],
    t_s: f64,
    seed: u64,
}

impl PhysicsStage {
    /// A stage at rest at the origin, time 0, using the default (event-driven) integrator.
    pub fn new(params: PlatformParams, seed: u64) -> Result<PhysicsStage, PlantError> {
        PhysicsStage::with_integrator(params, seed, Integrator::EventDriven)
    }

    /// Same as [`PhysicsStage::new`] with a chosen integrator (the reference RK4 is for
    /// validation: it is about a thousand times slower).
    pub fn with_integrator(
        params: PlatformParams,
        seed: u64,
        integrator: Integrator,
    ) -> Result<PhysicsStage, PlantError> {
        params.validate()?;
        let axes = Axis::ALL.map(|a| AxisSimulator::new(&params, a, seed, integrator));
        Ok(PhysicsStage {
            params,
            axes,
            t_s: 0.0,
            seed,
        })
    }

    /// The embedded default ISIR-robotex platform (no file on disk needed).
    pub fn default_platform(seed: u64) -> PhysicsStage {
        PhysicsStage::new(PlatformParams::default_platform(), seed)
            .expect("embedded default platform is valid")
    }

    /// Loads a platform file and builds the stage.
    pub fn from_file(path: &Path, seed: u64) -> Result<PhysicsStage, PlantError> {
        PhysicsStage::new(PlatformParams::from_file(path)?, seed)
    }

    pub fn params(&self) -> &PlatformParams {
        &self.params
    }
    pub fn seed(&self) -> u64 {
        self.seed
    }
    /// The simulator of one axis (diagnostics: internal state, step counts).
    pub fn axis_simulator(&self, axis: Axis) -> &AxisSimulator {
        &self.axes[axis.index()]
    }
}

impl Stage for PhysicsStage {
    fn axes(&self) -> &[Axis] {
        &Axis::ALL
    }

    fn set_drive(&mut self, axis: Axis, drive: Drive) -> Result<(), PlantError> {
        let t = self.t_s;
        self.axes[axis.index()].set_drive(drive, t)
    }

    fn stop(&mut self, axis: Axis) -> Result<(), PlantError> {
        self.axes[axis.index()].stop();
        Ok(())
    }

    fn drive(&self, axis: Axis) -> Option<Drive> {
        self.axes[axis.index()].requested_drive()
    }

    fn active_drive(&self, axis: Axis) -> Option<Drive> {
        self.axes[axis.index()].active_drive()
    }

    fn advance(&mut self, dt_s: f64) -> Result<(), PlantError> {
        crate::device::check_dt_s(dt_s)?;
        self.t_s += dt_s;
        let t = self.t_s;
        for a in &mut self.axes {
            a.advance_to(t);
        }
        Ok(())
    }

    fn time_s(&self) -> f64 {
        self.t_s
    }

    fn true_position_um(&self) -> Option<[f64; 3]> {
        let t = self.t_s;
        Some(self.axes.each_ref().map(|a| a.position_um(t)))
    }

    fn max_frequency_hz(&self) -> f64 {
        self.params.max_frequency_hz
    }
}
