//! Fuzzes the scenario parser: any text must load or give an error naming what is wrong,
//! never panic; a scenario that loads must give its trials or an error.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    if let Ok(s) = gam_scenarios::load_str(&text, "fuzz.toml") {
        for variant in [gam_scenarios::Variant::Id, gam_scenarios::Variant::Ood] {
            let _ = s.trial(variant, 0, s.trial_seed(0, variant, 0));
        }
    }
});
