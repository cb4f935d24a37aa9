//! The layer split of a DiT: head `[0,q)`, probe `[q,s)`, middle `[s,e)`, tail `[e,L)`.
//!
//! Residual Rescaling runs head + probe, compares the probe residual `p = h_s − h_q` with the one
//! of the last full step, and either recomputes the middle or reuses its residual `R = h_e − h_s`.

use std::fmt;
use std::ops::Range;

/// One of the four contiguous layer segments of a [`LayerSplit`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Segment {
    Head,
    Probe,
    Middle,
    Tail,
}

impl Segment {
    /// The four segments in execution order.
    pub const ALL: [Segment; 4] = [Segment::Head, Segment::Probe, Segment::Middle, Segment::Tail];
}

/// Boundaries `0 < q < s < e < L` of a DiT's layer split (wamachine-profiles.md §3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "RawSplit", into = "RawSplit")]
pub struct LayerSplit {
    q: usize,
    s: usize,
    e: usize,
    l: usize,
}

/// An invalid split: the boundaries must satisfy `0 < q < s < e < L`.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("invalid layer split q={q}, s={s}, e={e}, L={l}: need 0 < q < s < e < L")]
pub struct InvalidSplit {
    pub q: usize,
    pub s: usize,
    pub e: usize,
    pub l: usize,
}

impl LayerSplit {
    /// Validates `0 < q < s < e < L`.
    pub fn new(q: usize, s: usize, e: usize, l: usize) -> Result<Self, InvalidSplit> {
        if 0 < q && q < s && s < e && e < l {
            Ok(Self { q, s, e, l })
        } else {
            Err(InvalidSplit { q, s, e, l })
        }
    }

    pub fn q(&self) -> usize {
        self.q
    }
    pub fn s(&self) -> usize {
        self.s
    }
    pub fn e(&self) -> usize {
        self.e
    }
    /// Total number of layers `L`.
    pub fn num_layers(&self) -> usize {
        self.l
    }

    /// Layer range of one segment.
    pub fn range(&self, segment: Segment) -> Range<usize> {
        match segment {
            Segment::Head => 0..self.q,
            Segment::Probe => self.q..self.s,
            Segment::Middle => self.s..self.e,
            Segment::Tail => self.e..self.l,
        }
    }

    /// Layers evaluated when the middle is reused: `L − (e − s)`.
    pub fn layers_on_reuse(&self) -> usize {
        self.l - (self.e - self.s)
    }

    /// Layers skipped when the middle is reused: `e − s`.
    pub fn skipped_on_reuse(&self) -> usize {
        self.e - self.s
    }

    /// Checks that the split fits a model with `num_layers` layers.
    pub fn check_layers(&self, num_layers: usize) -> Result<(), InvalidSplit> {
        if self.l == num_layers {
            Ok(())
        } else {
            Err(InvalidSplit { q: self.q, s: self.s, e: self.e, l: num_layers })
        }
    }
}

impl fmt::Display for LayerSplit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "[0,{})[{},{})[{},{})[{},{})", self.q, self.q, self.s, self.s, self.e, self.e, self.l)
    }
}

#[derive(serde::Serialize, serde::Deserialize)]
struct RawSplit {
    q: usize,
    s: usize,
    e: usize,
    #[serde(rename = "L")]
    l: usize,
}

impl TryFrom<RawSplit> for LayerSplit {
    type Error = InvalidSplit;
    fn try_from(r: RawSplit) -> Result<Self, InvalidSplit> {
        LayerSplit::new(r.q, r.s, r.e, r.l)
    }
}

impl From<LayerSplit> for RawSplit {
    fn from(s: LayerSplit) -> Self {
        RawSplit { q: s.q, s: s.s, e: s.e, l: s.l }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validates_order() {
        assert!(LayerSplit::new(2, 4, 24, 28).is_ok());
        for (q, s, e, l) in [(0, 4, 24, 28), (4, 4, 24, 28), (2, 24, 24, 28), (2, 4, 28, 28), (5, 4, 24, 28)] {
            assert_eq!(LayerSplit::new(q, s, e, l), Err(InvalidSplit { q, s, e, l }));
        }
    }

    #[test]
    fn segments_tile_the_stack() {
        let split = LayerSplit::new(2, 7, 26, 30).unwrap();
        let ranges: Vec<_> = Segment::ALL.iter().map(|&seg| split.range(seg)).collect();
        assert_eq!(ranges, vec![0..2, 2..7, 7..26, 26..30]);
        assert_eq!(split.layers_on_reuse(), 11);
        assert_eq!(split.skipped_on_reuse(), 19);
        assert!(split.check_layers(30).is_ok());
        assert!(split.check_layers(28).is_err());
    }

    #[test]
    fn parses_from_toml_like_json_and_rejects_bad() {
        let ok: LayerSplit = serde_json::from_str(r#"{"q":2,"s":4,"e":26,"L":30}"#).unwrap();
        assert_eq!(ok.range(Segment::Middle), 4..26);
        let bad = serde_json::from_str::<LayerSplit>(r#"{"q":4,"s":2,"e":26,"L":30}"#);
        assert!(bad.unwrap_err().to_string().contains("need 0 < q < s < e < L"));
    }
}
