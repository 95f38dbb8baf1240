//! Mapping a model's classes to the ones seatrack reports: a COCO model's `person`
//! and `boat` are seatrack's person and boat; the classes the map does not name are
//! kept as `other:<model name>` (shown to the operator, never auto-locked, since the
//! auto-lock lists only seatrack's classes) or dropped before NMS.

use std::collections::BTreeMap;

use serde::Deserialize;

/// What happens to a model class the map does not name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OtherClasses {
    /// Reported as `other:<model name>`.
    #[default]
    Keep,
    /// Never reported.
    Drop,
}

/// The prefix of a kept class the map does not name.
pub const OTHER_PREFIX: &str = "other:";

/// Why a class map cannot be used with a model.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ClassMapError {
    #[error(
        "class_map names {0:?}, which is not one of the model's classes (see its class-names file)"
    )]
    UnknownClass(String),
    #[error("class_map maps {0:?} to an empty name")]
    EmptyTarget(String),
}

/// From model class ids to reported class ids and names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ClassMapping {
    /// Per model class: the reported class id, or `None` when dropped.
    to_output: Vec<Option<usize>>,
    names: Vec<String>,
}

impl ClassMapping {
    /// Every class reported under its model name.
    pub fn identity(model_names: &[String]) -> ClassMapping {
        ClassMapping {
            to_output: (0..model_names.len()).map(Some).collect(),
            names: model_names.to_vec(),
        }
    }

    /// `map` (model name -> seatrack name) applied to `model_names`; an empty map is
    /// the identity. Reported ids follow the model's class order, a name mapped to
    /// twice taking the id of its first model class.
    pub fn new(
        model_names: &[String],
        map: &BTreeMap<String, String>,
        other: OtherClasses,
    ) -> Result<ClassMapping, ClassMapError> {
        if map.is_empty() {
            return Ok(ClassMapping::identity(model_names));
        }
        for (from, to) in map {
            if !model_names.contains(from) {
                return Err(ClassMapError::UnknownClass(from.clone()));
            }
            if to.trim().is_empty() {
                return Err(ClassMapError::EmptyTarget(from.clone()));
            }
        }
        let mut names: Vec<String> = Vec::new();
        let mut to_output = Vec::with_capacity(model_names.len());
        for model_name in model_names {
            let reported = match (map.get(model_name), other) {
                (Some(to), _) => Some(to.trim().to_owned()),
                (None, OtherClasses::Keep) => Some(format!("{OTHER_PREFIX}{model_name}")),
                (None, OtherClasses::Drop) => None,
            };
            to_output.push(
                reported.map(|name| match names.iter().position(|n| *n == name) {
                    Some(id) => id,
                    None => {
                        names.push(name);
                        names.len() - 1
                    }
                }),
            );
        }
        // Not empty: the map names at least one model class, and each gets a name.
        Ok(ClassMapping { to_output, names })
    }

    /// The reported class of model class `model_class`, `None` when dropped.
    pub fn map(&self, model_class: usize) -> Option<usize> {
        self.to_output.get(model_class).copied().flatten()
    }

    /// Reported class names, indexed by reported class id.
    pub fn names(&self) -> &[String] {
        &self.names
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(list: &[&str]) -> Vec<String> {
        list.iter().map(|s| s.to_string()).collect()
    }

    fn map(pairs: &[(&str, &str)]) -> BTreeMap<String, String> {
        pairs
            .iter()
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .collect()
    }

    const COCO_HEAD: [&str; 9] = [
        "person",
        "bicycle",
        "car",
        "motorcycle",
        "airplane",
        "bus",
        "train",
        "truck",
        "boat",
    ];

    #[test]
    fn coco_to_seatrack_keeping_or_dropping_the_rest() {
        let coco = names(&COCO_HEAD);
        let ours = map(&[("person", "person"), ("boat", "boat")]);
        let kept = ClassMapping::new(&coco, &ours, OtherClasses::Keep).unwrap();
        assert_eq!(kept.names()[kept.map(0).unwrap()], "person");
        assert_eq!(kept.names()[kept.map(8).unwrap()], "boat");
        assert_eq!(kept.names()[kept.map(3).unwrap()], "other:motorcycle");
        assert_eq!(kept.names().len(), 9);
        assert_eq!(kept.map(9), None, "past the model's classes");

        let dropped = ClassMapping::new(&coco, &ours, OtherClasses::Drop).unwrap();
        assert_eq!(dropped.names(), ["person", "boat"]);
        assert_eq!(dropped.map(0), Some(0));
        assert_eq!(dropped.map(8), Some(1));
        assert_eq!(dropped.map(3), None);
    }

    #[test]
    fn several_model_classes_may_share_one_name() {
        let coco = names(&COCO_HEAD);
        let m = map(&[("car", "vehicle"), ("truck", "vehicle"), ("boat", "boat")]);
        let c = ClassMapping::new(&coco, &m, OtherClasses::Drop).unwrap();
        assert_eq!(c.names(), ["vehicle", "boat"]);
        assert_eq!((c.map(2), c.map(7), c.map(8)), (Some(0), Some(0), Some(1)));
    }

    #[test]
    fn an_empty_map_is_the_identity() {
        let ours = names(&["person", "life_ring", "buoy", "boat", "debris"]);
        for other in [OtherClasses::Keep, OtherClasses::Drop] {
            let c = ClassMapping::new(&ours, &BTreeMap::new(), other).unwrap();
            assert_eq!(c, ClassMapping::identity(&ours));
            assert_eq!(c.names(), ours.as_slice());
        }
    }

    #[test]
    fn bad_maps_are_clear_errors() {
        let coco = names(&COCO_HEAD);
        let err =
            ClassMapping::new(&coco, &map(&[("persn", "person")]), OtherClasses::Keep).unwrap_err();
        assert_eq!(err, ClassMapError::UnknownClass("persn".into()));
        assert!(err.to_string().contains("not one of the model's classes"));
        let err = ClassMapping::new(&coco, &map(&[("boat", " ")]), OtherClasses::Keep).unwrap_err();
        assert_eq!(err, ClassMapError::EmptyTarget("boat".into()));
    }
}
