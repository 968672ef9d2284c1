//! The label set of the simulator: a subset of the SemanticKITTI classes, with the same ids.
//!
//! A `.label` file holds one `u32` per point: the class id in the lower 16 bits and an
//! instance id in the upper 16 bits (SemanticKITTI layout). Instance ids are non-zero only for
//! vehicles (each parked or moving car has its own); every other class has instance 0.
//!
//! | id  | class          | what produces it                                        |
//! |-----|----------------|---------------------------------------------------------|
//! | 10  | car            | parked cars (body, cabin, wheels)                       |
//! | 40  | road           | terrain inside a carriageway                            |
//! | 44  | parking        | the kerbside parking strip of streets that allow it     |
//! | 48  | sidewalk       | sidewalk slabs, including their kerb face               |
//! | 50  | building       | buildings, wings and roofs                              |
//! | 51  | fence          | fences and low walls (SemanticKITTI counts small walls as fence) |
//! | 70  | vegetation     | tree crowns and hedges                                  |
//! | 71  | trunk          | tree trunks                                             |
//! | 72  | terrain        | ground outside carriageways (grass, soil)               |
//! | 80  | pole           | street-light poles and sign posts                       |
//! | 81  | traffic-sign   | sign plates                                             |
//! | 252 | moving-car     | cars of the optional traffic                            |

/// A semantic class with its SemanticKITTI id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u16)]
pub enum Class {
    /// Parked car (10).
    Car = 10,
    /// Carriageway (40).
    Road = 40,
    /// Kerbside parking strip (44).
    Parking = 44,
    /// Sidewalk and kerb (48).
    Sidewalk = 48,
    /// Building (50).
    Building = 50,
    /// Fence or low wall (51).
    Fence = 51,
    /// Tree crown or hedge (70).
    Vegetation = 70,
    /// Tree trunk (71).
    Trunk = 71,
    /// Ground outside the carriageway (72).
    Terrain = 72,
    /// Pole (80).
    Pole = 80,
    /// Traffic-sign plate (81).
    TrafficSign = 81,
    /// Car of the optional traffic (252).
    MovingCar = 252,
}

impl Class {
    /// Every class, in id order.
    pub const ALL: [Class; 12] = [
        Class::Car,
        Class::Road,
        Class::Parking,
        Class::Sidewalk,
        Class::Building,
        Class::Fence,
        Class::Vegetation,
        Class::Trunk,
        Class::Terrain,
        Class::Pole,
        Class::TrafficSign,
        Class::MovingCar,
    ];

    /// The SemanticKITTI id.
    pub fn id(self) -> u16 {
        self as u16
    }

    /// The class of a SemanticKITTI id (the lower 16 bits of a label), if it is in this set.
    pub fn from_id(id: u16) -> Option<Class> {
        Class::ALL.iter().copied().find(|c| c.id() == id)
    }

    /// The SemanticKITTI name.
    pub fn name(self) -> &'static str {
        match self {
            Class::Car => "car",
            Class::Road => "road",
            Class::Parking => "parking",
            Class::Sidewalk => "sidewalk",
            Class::Building => "building",
            Class::Fence => "fence",
            Class::Vegetation => "vegetation",
            Class::Trunk => "trunk",
            Class::Terrain => "terrain",
            Class::Pole => "pole",
            Class::TrafficSign => "traffic-sign",
            Class::MovingCar => "moving-car",
        }
    }

    /// Diffuse reflectivity of the class's material \[1\], the intensity of a return at normal
    /// incidence. Chosen so that simulated mean intensities per class come close to those of
    /// KITTI sequence 00 (road 0.21, sidewalk 0.30, vegetation 0.33, building 0.43, car 0.15).
    /// Objects vary around this value (see the world generator).
    pub fn reflectivity(self) -> f32 {
        match self {
            Class::Car | Class::MovingCar => 0.25,
            Class::Road => 0.26,
            Class::Parking => 0.34,
            Class::Sidewalk => 0.36,
            Class::Building => 0.50,
            Class::Fence => 0.36,
            Class::Vegetation => 0.40,
            Class::Trunk => 0.34,
            Class::Terrain => 0.38,
            Class::Pole => 0.30,
            Class::TrafficSign => 0.85,
        }
    }

    /// Whether returns scatter inside the object's volume (tree crowns, hedges) rather than on
    /// its surface.
    pub fn is_porous(self) -> bool {
        self == Class::Vegetation
    }
}

/// Packs a class and an instance id into a SemanticKITTI `u32` label.
pub fn pack_label(class: Class, instance: u16) -> u32 {
    u32::from(class.id()) | (u32::from(instance) << 16)
}

/// Splits a SemanticKITTI `u32` label into its class id and instance id.
pub fn unpack_label(label: u32) -> (u16, u16) {
    ((label & 0xffff) as u16, (label >> 16) as u16)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_round_trip_and_match_semantic_kitti() {
        for c in Class::ALL {
            assert_eq!(Class::from_id(c.id()), Some(c));
        }
        assert_eq!(Class::Road.id(), 40);
        assert_eq!(Class::Building.id(), 50);
        assert_eq!(Class::Vegetation.id(), 70);
        assert_eq!(Class::MovingCar.id(), 252);
        assert_eq!(Class::from_id(11), None);
    }

    #[test]
    fn labels_pack_class_low_and_instance_high() {
        let l = pack_label(Class::Car, 513);
        assert_eq!(l, 10 | (513 << 16));
        assert_eq!(unpack_label(l), (10, 513));
    }
}
