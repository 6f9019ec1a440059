//! Per-object recall tables of the LineMOD and BOP protocols: ADD(S) < 0.1·diameter
//! (LineMOD, Occlusion-LineMOD) and the BOP19 average recalls of VSD, MSSD and MSPD.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;

use crate::{ar_mspd, ar_mssd, ar_vsd, recall};

/// The errors of one GT target. Distances in metres, MSPD in pixels already scaled by
/// `640 / image_width` (BOP). `None` = no estimate for the target (a miss).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TargetErrors {
    pub obj_id: u32,
    pub name: String,
    /// ADD(S) of the LineMOD protocol uses ADD-S for symmetric objects.
    pub symmetric: bool,
    /// Object diameter (m).
    pub diameter: f64,
    pub add: Option<f64>,
    pub adds: Option<f64>,
    /// MSSD (m), sphere-gated as BOP does (∞ when ‖t̂ − t̄‖ ≥ diameter).
    pub mssd: Option<f64>,
    /// MSPD (px × 640 / width).
    pub mspd: Option<f64>,
    /// VSD errors per τ of [`crate::vsd_taus`] (1 everywhere when BOP's sphere-projection
    /// gate fails). `None` for a miss, and also when VSD could not be computed (no test
    /// depth or a model without faces): a target with an estimate (`add` set) but no
    /// VSD makes the whole table's AR_VSD unavailable.
    pub vsd: Option<Vec<f64>>,
}

impl TargetErrors {
    fn add_s_over_d(&self) -> f64 {
        let e = if self.symmetric { self.adds } else { self.add };
        e.map(|e| e / self.diameter).unwrap_or(f64::INFINITY)
    }
    fn mssd_over_d(&self) -> f64 {
        self.mssd.map(|e| e / self.diameter).unwrap_or(f64::INFINITY)
    }
    fn mspd_or_inf(&self) -> f64 {
        self.mspd.unwrap_or(f64::INFINITY)
    }
}

/// One row of a [`RecallTable`]; all values are percentages.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RecallRow {
    /// `None` for the ALL and MEAN rows.
    pub obj_id: Option<u32>,
    pub name: String,
    pub n: usize,
    /// LineMOD ADD(S)-0.1d: share of targets with ADD(S) < 0.1 · diameter.
    pub add_s_01d: f64,
    /// BOP19 AR_MSSD (mean recall over θ = 0.05 … 0.5 of the diameter).
    pub ar_mssd: f64,
    /// BOP19 AR_MSPD (mean recall over θ = 5 … 50 px at 640 px width).
    pub ar_mspd: f64,
    /// BOP19 AR_VSD (mean recall over τ, θ = 0.05 … 0.5); `None` when some target
    /// with an estimate has no VSD (no test depth, or a point-only model).
    pub ar_vsd: Option<f64>,
    /// BOP's AR = mean of AR_VSD, AR_MSSD and AR_MSPD; without VSD, the mean of the
    /// other two (see `ar_vsd`).
    pub ar: f64,
}

impl RecallRow {
    fn from_targets(obj_id: Option<u32>, name: String, t: &[&TargetErrors]) -> Self {
        let add_s: Vec<f64> = t.iter().map(|r| r.add_s_over_d()).collect();
        let mssd: Vec<f64> = t.iter().map(|r| r.mssd_over_d()).collect();
        let mspd: Vec<f64> = t.iter().map(|r| r.mspd_or_inf()).collect();
        let (a, b) = (100.0 * ar_mssd(&mssd), 100.0 * ar_mspd(&mspd));
        let has_vsd = t.iter().all(|r| r.add.is_none() || r.vsd.is_some());
        let v = has_vsd.then(|| {
            let e: Vec<Vec<f64>> = t.iter().map(|r| r.vsd.clone().unwrap_or_default()).collect();
            100.0 * ar_vsd(&e)
        });
        RecallRow {
            obj_id,
            name,
            n: t.len(),
            add_s_01d: 100.0 * recall(&add_s, 0.1),
            ar_mssd: a,
            ar_mspd: b,
            ar_vsd: v,
            ar: match v {
                Some(v) => (v + a + b) / 3.0,
                None => 0.5 * (a + b),
            },
        }
    }
}

/// Per-object recalls with the pooled row ALL (every target in one set, as BOP computes
/// a dataset's AR) and the class mean MEAN (as LineMOD papers average objects).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RecallTable {
    rows: Vec<RecallRow>,
    all: RecallRow,
    mean: RecallRow,
}

impl RecallTable {
    pub fn from_targets(targets: &[TargetErrors]) -> Self {
        let mut by_obj: BTreeMap<u32, Vec<&TargetErrors>> = BTreeMap::new();
        for t in targets {
            by_obj.entry(t.obj_id).or_default().push(t);
        }
        let rows: Vec<RecallRow> = by_obj
            .iter()
            .map(|(id, t)| {
                let name = t.first().map(|r| r.name.clone()).unwrap_or_default();
                RecallRow::from_targets(Some(*id), name, t)
            })
            .collect();
        let every: Vec<&TargetErrors> = targets.iter().collect();
        let all = RecallRow::from_targets(None, "ALL".into(), &every);
        let k = rows.len() as f64;
        let avg = |f: fn(&RecallRow) -> f64| rows.iter().map(f).sum::<f64>() / k;
        let mean = RecallRow {
            obj_id: None,
            name: "MEAN".into(),
            n: targets.len(),
            add_s_01d: avg(|r| r.add_s_01d),
            ar_mssd: avg(|r| r.ar_mssd),
            ar_mspd: avg(|r| r.ar_mspd),
            ar_vsd: rows.iter().map(|r| r.ar_vsd).sum::<Option<f64>>().map(|s| s / k),
            ar: avg(|r| r.ar),
        };
        RecallTable { rows, all, mean }
    }

    pub fn rows(&self) -> &[RecallRow] {
        &self.rows
    }
    pub fn all(&self) -> &RecallRow {
        &self.all
    }
    pub fn mean(&self) -> &RecallRow {
        &self.mean
    }

    /// A Markdown table (per-object rows, ALL, MEAN) with a legend line.
    pub fn to_markdown(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "LineMOD ADD(S)-0.1d (ADD-S for symmetric objects) and BOP19 AR of VSD / MSSD / \
             MSPD, in percent; AR = their mean (of MSSD and MSPD only where VSD is `–`: no \
             test depth or a point-only model). ALL = every target pooled (BOP's dataset \
             AR); MEAN = mean over objects."
        );
        let _ = writeln!(s);
        let _ = writeln!(s, "| id | object | n | ADD(S)-0.1d | AR_VSD | AR_MSSD | AR_MSPD | AR |");
        let _ = writeln!(s, "|---:|---|---:|---:|---:|---:|---:|---:|");
        for r in self.rows.iter().chain([&self.all, &self.mean]) {
            let id = r.obj_id.map(|i| i.to_string()).unwrap_or_default();
            let _ = writeln!(
                s,
                "| {} | {} | {} | {:.2} | {} | {:.2} | {:.2} | {:.2} |",
                id,
                r.name.replace('|', "\\|"),
                r.n,
                r.add_s_01d,
                r.ar_vsd.map(|v| format!("{v:.2}")).unwrap_or_else(|| "–".into()),
                r.ar_mssd,
                r.ar_mspd,
                r.ar
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(obj: u32, sym: bool, add: Option<f64>, adds: Option<f64>) -> TargetErrors {
        TargetErrors {
            obj_id: obj,
            name: format!("o{obj}"),
            symmetric: sym,
            diameter: 0.1,
            add,
            adds,
            mssd: add,
            mspd: add.map(|a| a * 1000.0),
            vsd: None,
        }
    }

    #[test]
    fn add_s_uses_adds_only_for_symmetric_objects() {
        let targets = vec![
            t(1, false, Some(0.005), Some(0.001)), // hit
            t(1, false, Some(0.02), Some(0.001)),  // ADD 0.2 d: miss despite small ADD-S
            t(2, true, Some(0.02), Some(0.001)),   // symmetric: ADD-S decides, hit
            t(2, true, None, None),                // no estimate: miss
        ];
        let tab = RecallTable::from_targets(&targets);
        assert_eq!(tab.rows().len(), 2);
        assert_eq!(tab.rows()[0].add_s_01d, 50.0);
        assert_eq!(tab.rows()[1].add_s_01d, 50.0);
        assert_eq!(tab.all().add_s_01d, 50.0);
        assert_eq!(tab.all().n, 4);
    }

    #[test]
    fn ar_counts_thresholds() {
        // MSSD 0.012 m = 0.12 d: below θ = 0.15 … 0.5 (8 of 10 thresholds).
        // MSPD 12 px: below 15 … 50 (8 of 10).
        let targets = vec![t(1, false, Some(0.012), Some(0.012))];
        let tab = RecallTable::from_targets(&targets);
        assert!((tab.all().ar_mssd - 80.0).abs() < 1e-9, "{}", tab.all().ar_mssd);
        assert!((tab.all().ar_mspd - 80.0).abs() < 1e-9);
        assert!((tab.all().ar - 80.0).abs() < 1e-9);
        let md = tab.to_markdown();
        assert!(md.contains("| 1 | o1 | 1 | 0.00 | – | 80.00 | 80.00 | 80.00 |"), "{md}");
        // With VSD 0.22 at every τ (6 of 10 thresholds): AR = (60 + 80 + 80) / 3.
        let mut with = targets.clone();
        with[0].vsd = Some(vec![0.22; 10]);
        let tab = RecallTable::from_targets(&with);
        assert!((tab.all().ar_vsd.unwrap_or(0.0) - 60.0).abs() < 1e-9);
        assert!((tab.all().ar - 220.0 / 3.0).abs() < 1e-9);
        // A miss needs no VSD; an estimate without one makes AR_VSD unavailable.
        with.push(t(1, false, None, None));
        assert!(RecallTable::from_targets(&with).all().ar_vsd.is_some());
        with.push(t(1, false, Some(0.001), None));
        assert_eq!(RecallTable::from_targets(&with).all().ar_vsd, None);
    }

    #[test]
    fn mean_differs_from_pooled_when_counts_differ() {
        let mut targets = vec![t(1, false, Some(0.001), None); 3];
        targets.push(t(2, false, None, None));
        let tab = RecallTable::from_targets(&targets);
        assert_eq!(tab.all().add_s_01d, 75.0);
        assert_eq!(tab.mean().add_s_01d, 50.0);
    }
}
