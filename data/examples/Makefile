# The default study as a Makefile: one target per stage, and `make` re-runs only what changed.
#
#   make -f data/examples/Makefile                      # everything (both chains) into data/store
#   make -f data/examples/Makefile model EPOCHS=20      # up to fit; changing EPOCHS re-runs fit, not simulate
#   make -f data/examples/Makefile logs-report          # ingest -> fit -> report on the example logs
#   make -f data/examples/Makefile clean-stamps         # forget the stamps (the store keeps the artifacts)
#
# Each target runs one `midle <stage> ... --json` and keeps its JSON (artifact id, path, summary) in a
# stamp file under $(STAMPS); the next stage is given the artifact's id read from that stamp, so
# every stage is fed by id. A stamp depends on the stamps of its inputs and on a one-line file of
# its own settings ($(STAMPS)/<stage>.args) that is rewritten only when the settings change. If a
# stamp is deleted, its stage runs again and midle answers "up to date" without recomputing.
# A failed stage leaves no stamp (.DELETE_ON_ERROR), so the next `make` retries it.

MIDLE  ?= $(if $(wildcard .venv/bin/midle),.venv/bin/midle,midle)
PYTHON ?= $(if $(wildcard .venv/bin/python),.venv/bin/python,python3)
STORE  ?= data/store
STAMPS ?= $(STORE)/make

# the simulated chain
TASK          ?= lunar-lander
SEED          ?= 0
EPISODES      ?= 50
STEPS         ?=
EPOCHS        ?= 50
BASELINES     ?= active-teach oracle
TIMESTEPS     ?= 150000
N_ENVS        ?= 64
EVAL_SEEDS    ?= 20
EVAL_EPISODES ?= 10
# the example logs
LOGS      ?= data/examples/csv/arm_study.csv
MAPPING   ?= data/examples/csv/mapping.toml
LOGS_TASK ?= robot-arm
LOGS_FPS  ?= 5

ARGS_simulate := --task $(TASK) --seed $(SEED) --episodes $(EPISODES) $(if $(STEPS),--steps $(STEPS))
ARGS_fit      := --seed $(SEED) --epochs $(EPOCHS)
ARGS_teach    := --seed $(SEED) --timesteps $(TIMESTEPS) --n-envs $(N_ENVS) $(TEACH_EXTRA)
ARGS_evaluate := --seeds $(EVAL_SEEDS) --episodes $(EVAL_EPISODES) $(EVALUATE_EXTRA)
ARGS_report   := $(REPORT_EXTRA)
ARGS_ingest   := --task $(LOGS_TASK) --mapping $(MAPPING) --fps $(LOGS_FPS)

S   := --store $(STORE) --json
# the artifact id in a stamp (a stage's {"artifact": {"id": ...}}, or a report's {"id": ...})
id   = $$($(PYTHON) -c 'import json, sys; d = json.load(open(sys.argv[1])); print((d.get("artifact") or d)["id"])' $(1))
POLICIES := $(foreach b,$(BASELINES),$(STAMPS)/policy-$(b).json)

.PHONY: all demos model policies evaluation report logs logs-model logs-report clean-stamps FORCE
.DELETE_ON_ERROR:

all: report logs-report
	@echo "reports: $(STORE)/report/$(call id,$(STAMPS)/report.json) and $(STORE)/report/$(call id,$(STAMPS)/logs-report.json)"

demos: $(STAMPS)/demos.json
model: $(STAMPS)/model.json
policies: $(POLICIES)
evaluation: $(STAMPS)/evaluation.json
report: $(STAMPS)/report.json
logs: $(STAMPS)/logs.json
logs-model: $(STAMPS)/logs-model.json
logs-report: $(STAMPS)/logs-report.json

# a stage's settings, rewritten only when they differ from the last run's
$(STAMPS)/%.args: FORCE
	@mkdir -p $(@D)
	@echo '$(strip $(ARGS_$*))' | cmp -s - $@ || echo '$(strip $(ARGS_$*))' > $@

$(STAMPS)/demos.json: $(STAMPS)/simulate.args
	$(MIDLE) simulate $(ARGS_simulate) $(S) > $@

$(STAMPS)/model.json: $(STAMPS)/demos.json $(STAMPS)/fit.args
	$(MIDLE) fit --demos $(call id,$<) $(ARGS_fit) $(S) > $@

$(STAMPS)/policy-%.json: $(STAMPS)/model.json $(STAMPS)/teach.args
	$(MIDLE) teach --model $(call id,$<) --baseline $* $(ARGS_teach) $(S) > $@

$(STAMPS)/evaluation.json: $(POLICIES) $(STAMPS)/evaluate.args
	$(MIDLE) evaluate $(foreach p,$(POLICIES),--policy $(call id,$(p))) $(ARGS_evaluate) $(S) > $@

$(STAMPS)/report.json: $(STAMPS)/evaluation.json $(STAMPS)/model.json $(STAMPS)/demos.json $(STAMPS)/report.args
	$(MIDLE) report --evaluation $(call id,$(STAMPS)/evaluation.json) --model $(call id,$(STAMPS)/model.json) \
		--demos $(call id,$(STAMPS)/demos.json) $(ARGS_report) $(S) > $@

$(STAMPS)/logs.json: $(LOGS) $(MAPPING) $(STAMPS)/ingest.args
	$(MIDLE) ingest $(LOGS) $(ARGS_ingest) $(S) > $@

$(STAMPS)/logs-model.json: $(STAMPS)/logs.json $(STAMPS)/fit.args
	$(MIDLE) fit --demos $(call id,$<) $(ARGS_fit) $(S) > $@

$(STAMPS)/logs-report.json: $(STAMPS)/logs-model.json $(STAMPS)/logs.json $(STAMPS)/report.args
	$(MIDLE) report --model $(call id,$<) --demos $(call id,$(STAMPS)/logs.json) $(ARGS_report) $(S) > $@

clean-stamps:
	rm -rf $(STAMPS)
