//! The tokenizer covers every word flood-synth can say and hashes the rest stably.

use avery_model::{ModelConfig, Tokenizer};

#[test]
fn every_generator_word_has_its_own_id() {
    let tok = Tokenizer::new(&ModelConfig::avery_tiny().text);
    let missing: Vec<String> = flood_synth::vocabulary()
        .into_iter()
        .filter(|w| !tok.knows(w))
        .collect();
    assert!(
        missing.is_empty(),
        "add these to model/assets/vocab.txt (append only): {missing:?}"
    );
}

#[test]
fn unknown_words_hash_into_buckets_deterministically() {
    let cfg = ModelConfig::avery_tiny().text;
    let tok = Tokenizer::new(&cfg);
    let a = tok.encode("Highlight the KAYAKS near the levee!");
    let b = tok.encode("highlight the kayaks near the levee");
    assert_eq!(a, b);
    assert_eq!(a[0], 1, "BOS first");
    assert!(a.iter().all(|&id| (id as usize) < tok.vocab_size()));
    let first_bucket = tok.vocab_size() - cfg.oov_buckets;
    assert!(a[3] as usize >= first_bucket, "kayaks is out of vocabulary");
    assert!((a[1] as usize) < first_bucket, "highlight is known");
}

#[test]
fn long_prompts_are_cut_and_empty_prompts_are_just_bos() {
    let cfg = ModelConfig::avery_tiny().text;
    let tok = Tokenizer::new(&cfg);
    let long = "people ".repeat(100);
    assert_eq!(tok.encode(&long).len(), cfg.max_len);
    assert_eq!(tok.encode("  ?! "), vec![1]);
    let batch = tok
        .batch(&["how many boats", "where"], &candle_core::Device::Cpu)
        .unwrap();
    assert_eq!(batch.ids.dims(), &[2, 4]);
    assert_eq!(
        batch.mask.to_vec2::<f32>().unwrap(),
        vec![vec![1., 1., 1., 1.], vec![1., 1., 0., 0.]]
    );
}

#[test]
fn the_count_prompts_of_a_summary_use_only_known_words() {
    let tok = Tokenizer::new(&ModelConfig::avery_tiny().text);
    let regions = std::iter::once(None).chain(flood_synth::Quadrant::ALL.map(Some));
    for region in regions {
        let prompts = avery_model::summary_count_prompts(region);
        assert_eq!(prompts.len(), flood_synth::SUMMARY_SUBJECTS.len());
        for p in &prompts {
            let unknown: Vec<String> = Tokenizer::words(p).filter(|w| !tok.knows(w)).collect();
            assert!(unknown.is_empty(), "{p:?} has unknown words {unknown:?}");
        }
        assert_eq!(
            region.is_some(),
            prompts.iter().all(|p| p.contains(" quadrant"))
        );
    }
}
