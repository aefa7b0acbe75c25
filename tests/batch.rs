//! A batching worker answers what a one-at-a-time worker answers: Insight packets of every tier
//! and several frames, finished in one batch (`avery_worker::answer_batch`), give the masks and
//! replies each gives alone, and a bad packet in the batch fails alone.

use avery_protocol::{encode, keys, AnswerBody, Message};
use flood_synth::{scene_seed, Scene, SceneConfig, Split};

#[test]
fn a_batch_answers_each_packet_as_it_would_be_answered_alone() {
    let model = avery_e2e::model();
    let size = model.config().image.img_size as u32;
    let prompts = [
        "highlight the people on the roofs",
        "where are the submerged vehicles?",
        "show the boats",
    ];
    let mut packets = Vec::new();
    for frame_id in 0..3u64 {
        let frame = Scene::generate(
            scene_seed(Split::Val, 0, frame_id),
            &SceneConfig {
                width: size,
                height: size,
            },
        )
        .image;
        let features = model.context_features(&frame).unwrap();
        for (t, tier) in model.config().tiers.iter().enumerate() {
            let latent = model.insight_head(&frame, &tier.name).unwrap();
            let uav = format!("uav-{}", 1 + t);
            let mut p = avery_packets::insight_packet(
                &model,
                &uav,
                frame_id,
                1,
                "i-1",
                prompts[(frame_id as usize + t) % prompts.len()],
                &tier.name,
                &latent,
                &features,
                1.0,
            )
            .unwrap();
            p.packet_id = 10 * frame_id + t as u64;
            let key = keys::insight_work(&uav, "w-1");
            packets.push((key, encode(&Message::Insight(p)).unwrap()));
        }
    }
    // A packet on another drone's key: refused, alone.
    let (_, stolen) = packets[0].clone();
    packets.push((keys::insight_work("uav-9", "w-1"), stolen));
    let items: Vec<(&str, &[u8])> = packets
        .iter()
        .map(|(k, b)| (k.as_str(), b.as_slice()))
        .collect();
    let batched = avery_worker::answer_batch(&model, "w-1", &items);
    assert_eq!(batched.len(), items.len());
    let mut masks = 0;
    for ((key, bytes), got) in items.iter().zip(&batched) {
        let alone = avery_worker::answer(&model, "w-1", key, bytes);
        match (alone, got) {
            (Ok(alone), Ok(got)) => {
                assert_eq!(alone.id, got.id);
                assert_eq!(alone.tier, got.tier);
                let (
                    AnswerBody::Mask {
                        text: a_text,
                        mask: a,
                    },
                    AnswerBody::Mask {
                        text: b_text,
                        mask: b,
                    },
                ) = (&alone.body, &got.body)
                else {
                    panic!("an Insight answer without a mask: {:?}", got.body);
                };
                let (a, b) = (a.decode().unwrap(), b.decode().unwrap());
                let differ = a.iter().zip(&b).filter(|(x, y)| x != y).count();
                // Batched matrix products may round differently in the last bit: a pixel at the
                // threshold may flip, no more.
                assert!(
                    differ * 1000 <= a.len(),
                    "{key}: {differ} of {} pixels differ",
                    a.len()
                );
                if differ == 0 {
                    assert_eq!(a_text, b_text);
                }
                masks += 1;
            }
            (Err(_), Err(_)) => {}
            (alone, got) => panic!("{key}: alone {alone:?}, in the batch {got:?}"),
        }
    }
    assert_eq!(masks, items.len() - 1);
    assert!(
        batched.last().unwrap().is_err(),
        "the stolen packet was answered"
    );
}
