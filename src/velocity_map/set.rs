//! The set of velocity maps of a platform, one per (axis, direction), implementing
//! [`VelocityModel`] for the MPC prediction model and the ideal kinematic stage.

use super::error::{MapError, MapFileError};
use super::file::MapFile;
use super::poly::VelocityMap;
use crate::axis::{Axis, Direction, VelocityModel, VelocitySample};

const SLOTS: usize = 6;

/// Velocity maps indexed by (axis, direction). A missing map evaluates to zero velocity and zero
/// derivatives (the axis is modelled as immobile); use [`MapSet::require`] to insist on
/// coverage before a controller relies on the set.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MapSet {
    maps: [Option<VelocityMap>; SLOTS],
}

fn slot(axis: Axis, direction: Direction) -> usize {
    axis.index() * 2
        + match direction {
            Direction::Forward => 0,
            Direction::Backward => 1,
        }
}

impl MapSet {
    pub fn new() -> MapSet {
        MapSet::default()
    }

    /// Loads the maps of a map file (see [`MapFile::load`] for the checks).
    pub fn load(path: impl AsRef<std::path::Path>) -> Result<MapSet, MapFileError> {
        MapFile::load(path)?.map_set()
    }

    /// Inserts a map in the slot of its axis and direction, returning the one replaced.
    pub fn insert(&mut self, map: VelocityMap) -> Option<VelocityMap> {
        let s = slot(map.axis(), map.direction());
        self.maps[s].replace(map)
    }

    pub fn get(&self, axis: Axis, direction: Direction) -> Option<&VelocityMap> {
        self.maps[slot(axis, direction)].as_ref()
    }

    /// The map of (axis, direction), or [`MapError::MissingMap`].
    pub fn map(&self, axis: Axis, direction: Direction) -> Result<&VelocityMap, MapError> {
        self.get(axis, direction)
            .ok_or(MapError::MissingMap { axis, direction })
    }

    /// Maps present, ordered by axis then direction (forward first).
    pub fn iter(&self) -> impl Iterator<Item = &VelocityMap> {
        self.maps.iter().flatten()
    }

    pub fn len(&self) -> usize {
        self.iter().count()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Checks that both directions of every axis in `axes` have a map (e.g. `&Axis::PLANE`).
    pub fn require(&self, axes: &[Axis]) -> Result<(), MapError> {
        for &axis in axes {
            for direction in Direction::BOTH {
                self.map(axis, direction)?;
            }
        }
        Ok(())
    }
}

impl VelocityModel for MapSet {
    #[inline]
    fn sample(
        &self,
        axis: Axis,
        direction: Direction,
        amplitude_v: f64,
        frequency_hz: f64,
    ) -> VelocitySample {
        match &self.maps[slot(axis, direction)] {
            Some(m) => m.sample(amplitude_v, frequency_hz),
            None => VelocitySample::default(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::velocity_map::Domain;

    fn constant(axis: Axis, direction: Direction, v: f64) -> VelocityMap {
        VelocityMap::new(
            axis,
            direction,
            &[vec![v]],
            Domain::new(35.0, 90.0, 1.0, 20.0).unwrap(),
            35.0,
        )
        .unwrap()
    }

    #[test]
    fn slots_are_independent_and_missing_maps_are_zero() {
        let mut set = MapSet::new();
        assert!(set.require(&Axis::PLANE).is_err());
        for (i, axis) in Axis::PLANE.into_iter().enumerate() {
            for d in Direction::BOTH {
                let v = d.sign() * (i as f64 + 1.0);
                assert!(set.insert(constant(axis, d, v)).is_none());
            }
        }
        set.require(&Axis::PLANE).unwrap();
        assert_eq!(set.len(), 4);
        assert_eq!(
            set.velocity_um_s(Axis::Y, Direction::Backward, 50.0, 5.0),
            -2.0
        );
        assert_eq!(
            set.velocity_um_s(Axis::X, Direction::Forward, 50.0, 5.0),
            1.0
        );
        assert_eq!(
            set.sample(Axis::Z, Direction::Forward, 50.0, 5.0),
            VelocitySample::default()
        );
        let e = set.require(&[Axis::Z]).unwrap_err();
        assert_eq!(
            e.to_string(),
            "no velocity map for axis z, direction forward"
        );
        assert!(set
            .insert(constant(Axis::X, Direction::Forward, 3.0))
            .is_some());
        assert_eq!(
            set.velocity_um_s(Axis::X, Direction::Forward, 50.0, 5.0),
            3.0
        );
    }
}
